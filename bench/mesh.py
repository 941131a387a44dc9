"""Benchmark of ``directfusion mesh`` against Open3D's TSDF mesh extraction (issue 15, done-when 2).

Fuses TUM fr1/rpy frames 0-99 at the ground-truth poses (``bench/fr1_rpy.py``), meshes the stable
surfels (``mesh_from_surfels``, 1 cm voxels, what ``directfusion mesh`` runs) and extracts Open3D's
mesh of its 1 cm VoxelBlockGrid of the same undistorted frames and poses. Reports the faces, the
median distance of our vertices to the surface of Open3D's mesh (and, for reference, the surfels'
own distance to it), and times our meshing (TSDF from the surfels + marching cubes) beside Open3D's
``extract_triangle_mesh`` (median of 3 runs each). Targets: >= 20k faces, median distance <= 5 mm.

Where the distance comes from: vertices are spread evenly over the surface (one per voxel face)
while surfels are dense where the camera was close (their radius grows with depth), so the surfels'
median is taken mostly near the camera. The bench therefore also reports the surfels' median
weighted by their area (``radius^2``: the per-area figure comparable with the vertices'), both
medians by range (distance to the nearest camera position of the trajectory), and which of the two
meshes the measurements agree with: the median distance of the frames' depth points (3000 per
frame, back-projected at the poses) to each mesh, over the points within 5 cm of both, overall and
by range. And how much the reference itself moves with its one free setting: our vertices'
median distance to Open3D's mesh integrated with a 4-voxel truncation instead of its default 8
(a diagnostic of the reference, not the target figure).

    .venv/bin/python bench/mesh.py [--data ../shared/data] [--frames 100] [--png docs/mesh.png]

``--png`` also writes a small picture of the mesh (flat-shaded, vertex colours, seen from the
first camera pose pulled back) for the README. The last line of output is one JSON object.
"""

from __future__ import annotations


import numpy as np
from scipy.spatial import cKDTree

from fr1_rpy import arguments, data_dir, load, open3d_tsdf, timed
from results import emit  # bench/results.py: RESULTS.md and the JSON line

REPEATS = 3
RANGES_M = ((0.0, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 99.0))
RAW_PER_FRAME = 3000


def range_bins(rng: np.ndarray):
    """``(name, mask)`` of the range bins ``RANGES_M`` ("a-b m", ">a m") of ranges ``rng``."""
    for a, b in RANGES_M:
        yield (f"{a:g}-{b:g} m" if b < 99 else f">{a:g} m"), (rng >= a) & (rng < b)


def median_mm(d: np.ndarray) -> float:
    return float(np.median(d) * 1e3) if len(d) else float("nan")


def by_range(d: np.ndarray, rng: np.ndarray) -> dict:
    """``{"a-b m": {"share": ..., "median_mm": ...}}`` of distances ``d`` binned by range ``rng``."""
    return {name: {"share": float(m.mean()), "median_mm": median_mm(d[m])} for name, m in range_bins(rng)}


def weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    o = np.argsort(x)
    c = np.cumsum(w[o])
    return float(x[o][np.searchsorted(c, 0.5 * c[-1])])


def depth_points(s) -> np.ndarray:
    """``RAW_PER_FRAME`` back-projected depth points of every frame, world frame (fixed seed)."""
    rng = np.random.default_rng(0)
    K, out = s.intrinsics, []
    for i, (d, _) in sorted(s.frames.items()):
        v, u = np.nonzero(d > 0)
        k = rng.choice(len(v), min(RAW_PER_FRAME, len(v)), replace=False)
        v, u = v[k], u[k]
        z = d[v, u].astype(np.float64)
        X = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
        T = s.poses[i]
        out.append(X @ T[:3, :3].T + T[:3, 3])
    return np.vstack(out).astype(np.float32)




def picture(mesh, T_world_cam, intrinsics, path) -> None:
    """Render the mesh with Open3D's offscreen-free ray caster: per-pixel hit triangle, its
    vertex colours interpolated, shaded by the face normal."""
    import open3d as o3d  # heavy: bench only

    from directfusion.io.images import write_color

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    W, H = intrinsics.width, intrinsics.height
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(intrinsics.K), o3d.core.Tensor(np.linalg.inv(T_world_cam)), W, H)
    r = scene.cast_rays(rays)
    hit = np.isfinite(r["t_hit"].numpy())
    tri = r["primitive_ids"].numpy()[hit].astype(np.int64)
    uv = r["primitive_uvs"].numpy()[hit]
    f = mesh.faces[tri]
    w = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
    col = np.einsum("nk,nkc->nc", w, mesh.colors[f].astype(np.float64))
    n = r["primitive_normals"].numpy()[hit]
    d = rays.numpy()[..., 3:][hit]
    cos = np.abs(np.einsum("ij,ij->i", n, d / np.linalg.norm(d, axis=1, keepdims=True)))
    img = np.full((H, W, 3), 40, np.uint8)
    img[hit] = np.clip(col * (0.45 + 0.55 * cos)[:, None], 0, 255).astype(np.uint8)
    write_color(path, img)


def main() -> None:
    a = arguments(__doc__, 100, png="also write a picture of the mesh (README)").parse_args()

    import open3d as o3d  # heavy: the anchor

    from directfusion.surfel.mesh import mesh_from_surfels

    s = load(data_dir(a.data), a.frames)
    vbg, _ = open3d_tsdf(s)
    mesh, ours = timed(lambda: mesh_from_surfels(s.cloud, 0.01), REPEATS)
    ref, anchor = timed(lambda: vbg.extract_triangle_mesh(weight_threshold=1.0), REPEATS)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(ref.vertex.positions.to(o3d.core.float32), ref.triangle.indices.to(o3d.core.uint32))
    d_mesh = scene.compute_distance(o3d.core.Tensor(mesh.vertices.astype(np.float32))).numpy()
    d_surf = scene.compute_distance(o3d.core.Tensor(s.cloud.positions.astype(np.float32))).numpy()
    # how far the vertices are from the surfels' own planes (Gaussian-weighted over the 8 nearest)
    dn, nn = cKDTree(s.cloud.positions).query(mesh.vertices, k=8)
    off = np.einsum("vkj,vkj->vk", mesh.vertices[:, None, :] - s.cloud.positions[nn], s.cloud.normals[nn])
    wn = np.exp(-(dn / 0.01) ** 2) + 1e-12
    plane_mm = float(np.median(np.abs((off * wn).sum(1) / wn.sum(1))) * 1e3)
    cams = cKDTree(np.stack([T[:3, 3] for T in s.poses.values()]))
    # the depth points against both meshes, where both have a surface within 5 cm
    ours_scene = o3d.t.geometry.RaycastingScene()
    ours_scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    pts = depth_points(s)
    raw_ours = ours_scene.compute_distance(o3d.core.Tensor(pts)).numpy()
    raw_ref = scene.compute_distance(o3d.core.Tensor(pts)).numpy()
    both = (raw_ours < 0.05) & (raw_ref < 0.05)
    raw_by_range = {name: {"share": float(m.mean()), "to_ours_mm": median_mm(raw_ours[both][m]),
                           "to_open3d_mm": median_mm(raw_ref[both][m])}
                    for name, m in range_bins(cams.query(pts[both])[0])}
    vbg4, _ = open3d_tsdf(s, trunc_voxels=4.0)
    ref4 = vbg4.extract_triangle_mesh(weight_threshold=1.0)
    scene4 = o3d.t.geometry.RaycastingScene()
    scene4.add_triangles(ref4.vertex.positions.to(o3d.core.float32), ref4.triangle.indices.to(o3d.core.uint32))
    d_mesh4 = scene4.compute_distance(o3d.core.Tensor(mesh.vertices.astype(np.float32))).numpy()
    fig = {
        "faces": int(len(mesh.faces)), "vertices": int(len(mesh.vertices)),
        "median_vertex_to_open3d_mm": float(np.median(d_mesh) * 1e3),
        "p90_vertex_to_open3d_mm": float(np.percentile(d_mesh, 90) * 1e3),
        "median_surfel_to_open3d_mm": float(np.median(d_surf) * 1e3),
        "median_vertex_to_surfel_planes_mm": plane_mm,
        "median_surfel_to_open3d_area_weighted_mm": weighted_median(d_surf, np.asarray(s.cloud.radii, np.float64) ** 2) * 1e3,
        "vertex_to_open3d_by_range": by_range(d_mesh, cams.query(mesh.vertices)[0]),
        "surfel_to_open3d_by_range": by_range(d_surf, cams.query(s.cloud.positions)[0]),
        "depth_points_near_both": float(both.mean()),
        "median_depth_point_to_ours_mm": float(np.median(raw_ours[both]) * 1e3),
        "median_depth_point_to_open3d_mm": float(np.median(raw_ref[both]) * 1e3),
        "depth_points_by_range": raw_by_range,
        "median_vertex_to_open3d_trunc4_mm": float(np.median(d_mesh4) * 1e3),
        "open3d_faces": int(ref.triangle.indices.shape[0]), "surfels": len(s.cloud),
    }
    fig["faces_ok"] = fig["faces"] >= 20000
    fig["distance_ok"] = fig["median_vertex_to_open3d_mm"] <= 5.0
    print(f"fr1/rpy frames 0-{a.frames - 1} at ground truth: {len(s.cloud)} stable surfels")
    print(f"ours:   {fig['faces']} faces, {fig['vertices']} vertices, median distance to Open3D's surface "
          f"{fig['median_vertex_to_open3d_mm']:.2f} mm (p90 {fig['p90_vertex_to_open3d_mm']:.2f} mm; the surfels "
          f"themselves {fig['median_surfel_to_open3d_mm']:.2f} mm; to the surfels' own planes "
          f"{plane_mm:.2f} mm), {ours:.0f} ms")
    print(f"Open3D: {fig['open3d_faces']} faces, extract_triangle_mesh {anchor:.0f} ms")
    print(f"surfels to Open3D per area (radius^2 weighted): {fig['median_surfel_to_open3d_area_weighted_mm']:.2f} mm")
    for k in fig["vertex_to_open3d_by_range"]:
        v, u = fig["vertex_to_open3d_by_range"][k], fig["surfel_to_open3d_by_range"][k]
        print(f"  range {k:>7}: vertices {v['share']:.2f} of them, median {v['median_mm']:.2f} mm; "
              f"surfels {u['share']:.2f}, median {u['median_mm']:.2f} mm")
    print(f"depth points ({fig['depth_points_near_both']:.2f} of them near both meshes): median distance to ours "
          f"{fig['median_depth_point_to_ours_mm']:.2f} mm, to Open3D's {fig['median_depth_point_to_open3d_mm']:.2f} mm")
    for k, v in raw_by_range.items():
        print(f"  range {k:>7}: {v['share']:.2f} of them, to ours {v['to_ours_mm']:.2f} mm, to Open3D's {v['to_open3d_mm']:.2f} mm")
    print(f"reference's own spread: our vertices to Open3D's mesh with a 4-voxel truncation (default 8): "
          f"{fig['median_vertex_to_open3d_trunc4_mm']:.2f} mm")
    if a.png:
        first = min(s.poses)
        T = s.poses[first].copy()
        T[:3, 3] -= 0.6 * T[:3, 2]  # pulled back along the view: the whole first view in frame
        picture(mesh, T, s.intrinsics.scaled(0.5), a.png)  # a small PNG for the README
        print(f"written: {a.png}")
    emit("mesh", {"ours_ms": ours, "anchor_ms": anchor, "ratio": ours / anchor,
                      "anchor": "open3d_vbg_1cm_extract_triangle_mesh", **fig, "open3d_version": o3d.__version__})


if __name__ == "__main__":
    main()
