"""``directfusion render MAP.ply --rig RIG (--pose "tx ty tz qx qy qz qw" | --trajectory T.tum --frame N)
-o VIEW.png [--depth DEPTH.png]``: the surfel map as the rig's colour camera sees it from a pose.

The view is a pinhole image with the colour camera's ``K`` and size, no lens distortion (compare it
with undistorted frames); ``--depth`` writes the rendered depth in the rig's depth units
(CONVENTIONS.md, "Rendered views").
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from directfusion.cli import common
from directfusion.errors import OutputError
from directfusion.geometry import as_rigid
from directfusion.io.atomic import check_output_file
from directfusion.io.ply import read_surfel_ply
from directfusion.io.trajectory import read_tum
from directfusion.rig import load_rig

__all__ = ["command"]


def command(
    map_ply: Path = typer.Argument(..., metavar="MAP.ply", help="Surfel map (map.ply written by fuse or reconstruct)."),
    rig: str = typer.Option(..., "--rig", "-r", help="Rig file or preset (tum-fr1|tum-fr2|tum-fr3|d415-paper): its colour camera renders."),
    out: Path = typer.Option(..., "--out", "-o", help="Rendered colour image (PNG)."),
    pose: Optional[str] = typer.Option(None, "--pose", help="Camera pose T_world_cam as 'tx ty tz qx qy qz qw' (TUM order)."),
    trajectory: Optional[Path] = typer.Option(None, "--trajectory", "-t", help="TUM trajectory to take the pose from (with --frame)."),
    frame: Optional[int] = typer.Option(None, "--frame", help="Which pose of --trajectory: its N-th line (0-based, comments skipped)."),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Also write the rendered depth: 16-bit PNG in the rig's depth units, 0 = nothing."),
) -> None:
    # the stage (OpenCV) is imported here, not at the top, so that building the command table stays cheap
    from directfusion.io.images import write_color, write_depth
    from directfusion.surfel.render import PoseSpecError, depth_units, parse_pose, render_cloud

    if (pose is None) == (trajectory is None):
        raise PoseSpecError("give the camera pose either as --pose 'tx ty tz qx qy qz qw' or as --trajectory T.tum --frame N")
    if trajectory is None and frame is not None:
        raise PoseSpecError("--frame needs --trajectory")
    inputs = [p for p in (map_ply, trajectory) if p is not None]
    outputs = [p for p in (out, depth) if p is not None]
    for p in outputs:
        check_output_file(p, inputs=inputs)
    if depth is not None and out.expanduser().resolve() == depth.expanduser().resolve():
        raise OutputError("-o and --depth name the same file", out)
    if pose is not None:
        T = parse_pose(pose, "--pose")
        if T is None:
            raise PoseSpecError(f"--pose {pose!r}: expected seven numbers 'tx ty tz qx qy qz qw'")
        what = "given pose"
    else:
        if frame is None:
            raise PoseSpecError("--trajectory needs --frame N (the N-th pose of the file, 0-based)")
        traj = read_tum(trajectory)
        if not 0 <= frame < len(traj):
            raise PoseSpecError(f"--frame {frame}: the trajectory has {len(traj)} poses (0..{len(traj) - 1})", trajectory)
        T = as_rigid(traj.poses[frame], f"{trajectory}: pose {frame}")
        what = f"pose {frame} of {trajectory.name} (t={traj.timestamps[frame]:.6f})"
    r = load_rig(rig)
    camera = r.color.pinhole()
    cloud = read_surfel_ply(map_ply)
    if len(cloud) == 0:
        common.warn(f"{map_ply}: the map has no surfels; the view is empty")
    t0 = time.perf_counter()
    rgb, depth_m = render_cloud(cloud, T, camera)
    ms = (time.perf_counter() - t0) * 1e3
    write_color(out, rgb)
    if depth is not None:
        write_depth(depth, depth_units(depth_m, r.depth_scale))
    covered = float((depth_m > 0).mean())
    rows = [
        ("surfels", len(cloud)),
        ("camera", f"{r.color_camera} {camera.width}x{camera.height}, fx {camera.fx:.2f}, pinhole"),
        ("view", what),
        ("pixels covered", f"{100 * covered:.1f} %"),
        ("render time", f"{ms:.0f} ms"),
    ]
    rows += [(f"written: {p}", "") for p in outputs]
    common.print_summary(f"render: {map_ply}", rows)
