"""Dense surfel maps (paper section 2.5, eq. 18; ElasticFusion-style fusion).

Public API::

    from directfusion.surfel import FusionConfig, SurfelMap, fuse_capture

    smap = SurfelMap(intrinsics, FusionConfig())          # pinhole camera of the frames
    stats = smap.integrate(depth_m, color, T_world_cam, timestamp, frame_index, anchor=kf_id)
    cloud = smap.export(stable_only=True)                  # directfusion.io.ply.SurfelCloud
    smap.apply_anchor_corrections({kf_id: T_new_world @ inv(T_old_world)})

    result = fuse_capture(capture, trajectory, FusionConfig())   # whole capture, skips counted
    rgb, depth = render_cloud(result.cloud, T_world_cam, intrinsics)   # the map seen from a pose
    stats = write_outputs(result, out_dir)        # map.ply, preview.png, overview.png, stats.json
    evaluate_synthetic(result, synthetic_capture)                # surface error (mm), coverage

Modules: ``config`` (FusionConfig), ``measurement`` (vertex/normal maps, eq. 18 radii, Keller
confidences), ``store`` (block-structured struct of arrays with frustum-tested block bounds),
``map`` (SurfelMap), ``pipeline`` (fuse_capture, write_outputs), ``render`` (the splat renderer,
viewpoints, previews), ``mesh`` (triangle mesh from the surfels), ``evaluate`` (error and coverage against a known surface).
"""

from directfusion.surfel.config import FusionConfig
from directfusion.surfel.map import NO_ANCHOR, FrameStats, FusionError, SurfelMap
from directfusion.surfel.evaluate import evaluate_synthetic, surface_error
from directfusion.surfel.pipeline import SKIP_REASONS, FusionResult, fuse_capture, pose_at, write_outputs
from directfusion.surfel.render import (
    overview_pose,
    parse_pose,
    parse_preview_pose,
    preview_camera,
    preview_intrinsics,
    render_cloud,
    render_preview,
    splat,
)

__all__ = [
    "FusionConfig",
    "SurfelMap",
    "FrameStats",
    "FusionError",
    "NO_ANCHOR",
    "FusionResult",
    "fuse_capture",
    "pose_at",
    "write_outputs",
    "evaluate_synthetic",
    "surface_error",
    "SKIP_REASONS",
    "splat",
    "render_cloud",
    "parse_pose",
    "overview_pose",
    "preview_intrinsics",
    "parse_preview_pose",
    "preview_camera",
    "render_preview",
]
