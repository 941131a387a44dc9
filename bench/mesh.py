"""Benchmark of ``directfusion mesh`` against Open3D's TSDF mesh extraction (issue 15, done-when 2).

Fuses TUM fr1/rpy frames 0-99 at the ground-truth poses (``bench/fr1_rpy.py``), meshes the stable
surfels (``mesh_from_surfels``, 1 cm voxels, what ``directfusion mesh`` runs) and extracts Open3D's
mesh of its 1 cm VoxelBlockGrid of the same undistorted frames and poses. Reports the faces, the
median distance of our vertices to the surface of Open3D's mesh (and, for reference, the surfels'
own distance to it), and times our meshing (TSDF from the surfels + marching cubes) beside Open3D's
``extract_triangle_mesh`` (median of 3 runs each). Targets: >= 20k faces, median distance <= 5 mm.

    .venv/bin/python bench/mesh.py [--data ../shared/data] [--frames 100] [--png docs/mesh.png]

``--png`` also writes a small picture of the mesh (flat-shaded, vertex colours, seen from the
first camera pose pulled back) for the README. The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from fr1_rpy import data_dir, load, open3d_tsdf, timed
from results import emit  # bench/results.py: RESULTS.md and the JSON line

REPEATS = 3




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
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=None, help="shared data folder (default: $DIRECTFUSION_DATA or ../shared/data)")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--png", default=None, help="also write a picture of the mesh (README)")
    a = ap.parse_args()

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
    fig = {
        "faces": int(len(mesh.faces)), "vertices": int(len(mesh.vertices)),
        "median_vertex_to_open3d_mm": float(np.median(d_mesh) * 1e3),
        "p90_vertex_to_open3d_mm": float(np.percentile(d_mesh, 90) * 1e3),
        "median_surfel_to_open3d_mm": float(np.median(d_surf) * 1e3),
        "median_vertex_to_surfel_planes_mm": plane_mm,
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
