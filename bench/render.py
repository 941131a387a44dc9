"""Benchmark of ``directfusion render`` against Open3D's TSDF ray cast (issue 15, done-when 1).

Fuses TUM fr1/rpy frames 0-99 at the ground-truth poses (``bench/fr1_rpy.py``), then renders the
surfel map at the poses of frames 10, 30, 50, 70 and 90 with the colour camera's K (pinhole, what
``directfusion render`` draws) and ray casts Open3D's 1 cm VoxelBlockGrid of the same undistorted
frames at the same poses. Each view is scored against the real frame, undistorted with the rig's
distortion, on the frame's valid-depth pixels: the share the view covers, the mean absolute grey
level difference there (0-255, OpenCV's RGB->grey) and the median absolute depth difference (mm).
The map is scored twice: its stable surfels (what ``fuse`` writes) and all of them (``fuse
--all``; the like-for-like comparison with Open3D's ray cast at weight >= 1, which shows a surface
seen once). Targets (medians over the five poses): coverage >= 0.9x Open3D's, grey <= Open3D's + 1, depth
<= Open3D's + 2 mm. Both are timed per view (median of 5 repeats; Open3D with its default
threads, ours on one).

    .venv/bin/python bench/render.py [--data ../shared/data] [--frames 100] [--png docs/render.png]

``--png`` also writes, for the README, the real frame 50 (undistorted) beside our render of the map at
its pose and Open3D's ray cast, each at half size. The last line of output is one JSON object.
"""

from __future__ import annotations


import numpy as np

from fr1_rpy import DEPTH_MAX_M, arguments, data_dir, load, open3d_tsdf, timed
from results import emit  # bench/results.py: RESULTS.md and the JSON line

POSES = (10, 30, 50, 70, 90)
REPEATS = 5


def score(depth: np.ndarray, rgb: np.ndarray, real_depth: np.ndarray, real_rgb: np.ndarray) -> dict:
    """Coverage of the real frame's valid-depth pixels, mean grey difference, median depth difference (mm)."""
    import cv2

    valid = real_depth > 0
    got = valid & (depth > 0)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    real_grey = cv2.cvtColor(real_rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    return {
        "coverage": float(got.sum() / max(valid.sum(), 1)),
        "grey": float(np.abs(grey - real_grey)[got].mean()) if got.any() else float("nan"),
        "depth_mm": float(np.median(np.abs(depth - real_depth)[got]) * 1e3) if got.any() else float("nan"),
    }


def main() -> None:
    a = arguments(__doc__, 100, png="also write real | ours | Open3D at frame 50 (README)").parse_args()

    import open3d as o3d  # heavy: the anchor
    import open3d.core as o3c

    from directfusion.geometry import inv_T
    from directfusion.surfel.render import render_cloud

    s = load(data_dir(a.data), a.frames)
    vbg, o3d_integrate_s = open3d_tsdf(s)
    K = s.intrinsics
    Kt = o3c.Tensor(K.K, o3c.float64)
    print(f"fr1/rpy frames 0-{a.frames - 1} at ground truth: {len(s.cloud)} stable surfels "
          f"(fused in {s.fuse_s:.1f} s); Open3D TSDF {int(vbg.hashmap().size())} blocks "
          f"(integrated in {o3d_integrate_s:.1f} s); views {K.width}x{K.height} pinhole fx {K.fx:.1f}")
    hm = vbg.hashmap()
    coords = hm.key_tensor()[hm.active_buf_indices().to(o3c.int64)]  # every allocated block
    rows, ours_ms, o3d_ms = [], [], []
    for i in POSES:
        T = s.poses[i]
        real_depth, real_rgb = s.frames[i]
        (rgb, depth), ms = timed(lambda: render_cloud(s.cloud, T, K), REPEATS)
        ours_ms.append(ms)
        rgb_all, depth_all = render_cloud(s.cloud_all, T, K)
        ext = o3c.Tensor(inv_T(T), o3c.float64)

        def ray_cast():
            return vbg.ray_cast(coords, Kt, ext, K.width, K.height, render_attributes=["depth", "color"],
                                depth_scale=1.0, depth_min=0.1, depth_max=DEPTH_MAX_M, weight_threshold=1.0)

        r, ms = timed(ray_cast, REPEATS)
        o3d_ms.append(ms)
        o3d_depth = np.nan_to_num(r["depth"].numpy()[..., 0].astype(np.float32))
        o3d_depth[(o3d_depth <= 0) | (o3d_depth >= DEPTH_MAX_M)] = 0
        o3d_rgb = np.clip(np.rint(r["color"].numpy() * 255), 0, 255).astype(np.uint8)  # colours come back in 0..1
        if i == 50:
            views = (real_rgb, rgb_all, o3d_rgb)
        rows.append({"frame": i, "ours": score(depth, rgb, real_depth, real_rgb),
                     "ours_all": score(depth_all, rgb_all, real_depth, real_rgb),
                     "open3d": score(o3d_depth, o3d_rgb, real_depth, real_rgb)})

    names = {"ours": f"stable ({len(s.cloud)})", "ours_all": f"all ({len(s.cloud_all)})", "open3d": "Open3D"}
    print(f"{'frame':>5}  " + "  ".join(f"{n + ' cov/grey/depth mm':>34}" for n in names.values()))
    for r in rows:
        print(f"{r['frame']:>5}  " + "  ".join(
            f"{r[k]['coverage']:>16.3f} {r[k]['grey']:>7.2f} {r[k]['depth_mm']:>8.2f}" for k in names))
    med = {k: {m: float(np.median([r[k][m] for r in rows])) for m in ("coverage", "grey", "depth_mm")} for k in names}
    print("median " + "  ".join(f"{med[k]['coverage']:>16.3f} {med[k]['grey']:>7.2f} {med[k]['depth_mm']:>8.2f}"
                                 for k in names))
    t = med["open3d"]
    checks = {}
    for k in ("ours", "ours_all"):
        o = med[k]
        checks[k] = {"coverage_ok": o["coverage"] >= 0.9 * t["coverage"], "grey_ok": o["grey"] <= t["grey"] + 1.0,
                     "depth_ok": o["depth_mm"] <= t["depth_mm"] + 2.0}
        print(f"targets, {names[k]} surfels vs Open3D: " + ", ".join(f"{c} {v}" for c, v in checks[k].items()))
    ours, anchor = float(np.median(ours_ms)), float(np.median(o3d_ms))
    print(f"time per view: ours {ours:.0f} ms ({len(s.cloud)} surfels), Open3D ray cast {anchor:.0f} ms")
    if a.png:
        import cv2

        from directfusion.io.images import write_color

        half = [cv2.resize(v, (K.width // 2, K.height // 2), interpolation=cv2.INTER_AREA) for v in views]
        write_color(a.png, np.hstack(half))
        print(f"written: {a.png} (real frame 50 | ours, all surfels | Open3D)")
    emit("render", {
        "ours_ms": ours, "anchor_ms": anchor, "ratio": ours / anchor, "anchor": "open3d_vbg_1cm_ray_cast",
        "surfels": len(s.cloud), "surfels_all": len(s.cloud_all), "median": med, "targets": checks,
        "per_pose": rows,
        "open3d_version": o3d.__version__,
    })


if __name__ == "__main__":
    main()
