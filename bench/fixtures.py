"""Benchmark: synthetic room rendering per 640x480 frame, against Open3D's ray caster.

Runs, on the same trajectory frames: our colour+depth render (registered form), the d415 form
(colour render in rgb + depth render in left + noise), our depth-only ray casting, and Open3D's
``RaycastingScene.cast_rays`` (Embree BVH) on a triangle mesh of the same room (depth only), all
on one thread. Prints a table and, last, one JSON line.

    .venv/bin/python bench/fixtures.py [--frames 30]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from results import emit  # bench/results.py: RESULTS.md and the JSON line


def _room_mesh(room):
    import open3d as o3d

    verts, tris = [], []
    for solid in [room._solids[0]] + room.boxes:
        c = solid.corners()
        base = len(verts)
        verts.extend(c.tolist())
        # corner index = 4 ix + 2 iy + iz; two triangles per face
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        for a, b, cc, d in quads:
            tris.append([base + a, base + b, base + cc])
            tris.append([base + a, base + cc, base + d])
    scene = o3d.t.geometry.RaycastingScene(nthreads=1) if "nthreads" in o3d.t.geometry.RaycastingScene.__init__.__doc__ else o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.array(verts, np.float32)), o3d.core.Tensor(np.array(tris, np.uint32)))
    return scene


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    args = ap.parse_args()
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    from directfusion.fixtures import SyntheticCapture

    reg = SyntheticCapture(seed=0, form="registered", frames=args.frames)
    d415 = SyntheticCapture(seed=0, form="d415", frames=args.frames, noise=True)
    room = reg.room
    K = reg.rig.color
    rays_cam = room.pixel_rays(K).reshape(-1, 3).astype(np.float64)
    reg.frame(0), d415.frame(0)  # warm the ray caches
    ours_c, ours_d, ours_415, o3d_t = [], [], [], []
    scene = None
    try:
        scene = _room_mesh(room)
    except Exception as e:  # open3d missing or broken: report ours only
        print(f"open3d unavailable: {e}")
    max_err = 0.0
    for i in range(args.frames):
        T = reg.groundtruth.poses[i]
        t = time.perf_counter(); r = room.render(T, K); ours_c.append(time.perf_counter() - t)
        t = time.perf_counter(); room.render(T, K, color=False); ours_d.append(time.perf_counter() - t)
        d415._cache.clear()
        t = time.perf_counter(); d415.frame(i); ours_415.append(time.perf_counter() - t)
        if scene is not None:
            import open3d as o3d

            dirs = rays_cam @ T[:3, :3].T
            rays = np.concatenate([np.broadcast_to(T[:3, 3], dirs.shape), dirs], 1).astype(np.float32)
            rt = o3d.core.Tensor(rays)
            t = time.perf_counter(); hit = scene.cast_rays(rt)["t_hit"].numpy(); o3d_t.append(time.perf_counter() - t)
            max_err = max(max_err, float(np.abs(hit.reshape(K.shape) - r.depth).max()))
    ms = lambda v: 1e3 * float(np.median(v)) if v else float("nan")
    rows = [("ours: colour + depth + normals + ids (registered)", ms(ours_c)),
            ("ours: d415 frame (rgb colour + left depth + noise)", ms(ours_415)),
            ("ours: depth only (ray casting)", ms(ours_d)),
            ("open3d RaycastingScene.cast_rays: depth only", ms(o3d_t))]
    print(f"{'640x480 render, median over ' + str(args.frames) + ' frames':56s} {'ms':>8s}")
    for name, v in rows:
        print(f"{name:56s} {v:8.1f}")
    if o3d_t:
        print(f"max |depth ours - open3d| = {max_err:.2e} m")
    emit("fixtures", {"ours_color_ms": round(ms(ours_c), 2), "ours_d415_frame_ms": round(ms(ours_415), 2),
                      "ours_depth_ms": round(ms(ours_d), 2), "anchor_ms": round(ms(o3d_t), 2),
                      "ratio": round(ms(ours_d) / ms(o3d_t), 3) if o3d_t else None,
                      "max_depth_diff_m": max_err if o3d_t else None})


if __name__ == "__main__":
    main()
