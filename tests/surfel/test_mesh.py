"""Triangle meshes of surfel maps: on the true surface, coloured, oriented, no faces across holes;
``directfusion mesh`` and its errors; the PLY loads in trimesh and Open3D."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.io.ply import SurfelCloud, write_mesh_ply, write_surfel_ply
from directfusion.surfel import FusionConfig, SurfelMap
from directfusion.surfel.mesh import MeshError, mesh_from_surfels


def _plane_cloud(spacing=0.004, size=0.6, hole=None, z=1.0):
    """Surfels on the plane z = ``z`` facing -z (towards a camera at the origin), red for x < 0 and
    blue for x >= 0; ``hole`` = half width of a square hole around the origin."""
    a = np.arange(-size / 2, size / 2, spacing) + spacing / 3
    x, y = np.meshgrid(a, a)
    x, y = x.ravel(), y.ravel()
    if hole is not None:
        keep = (np.abs(x) > hole) | (np.abs(y) > hole)
        x, y = x[keep], y[keep]
    n = len(x)
    P = np.stack([x, y, np.full(n, z)], 1).astype(np.float32)
    N = np.tile(np.float32([0, 0, -1]), (n, 1))
    C = np.where((x < 0)[:, None], np.uint8([200, 20, 20]), np.uint8([20, 20, 200])).astype(np.uint8)
    return SurfelCloud(P, N, C, np.full(n, spacing, np.float32), np.full(n, 5.0, np.float32))


@pytest.mark.parametrize("z", [1.0, 1.0037])  # on the voxel corners, and between them
def test_plane_mesh_lies_on_the_plane_coloured_and_facing_the_camera(z):
    m = mesh_from_surfels(_plane_cloud(z=z), voxel_m=0.01)
    assert len(m.faces) > 3000 and m.faces.dtype == np.int32
    assert np.abs(m.vertices[:, 2] - z).max() < 1e-4  # a plane's TSDF is exact
    # colours follow the surfels (away from the colour boundary at x = 0)
    red, blue = m.vertices[:, 0] < -0.02, m.vertices[:, 0] > 0.02
    assert (m.colors[red] == [200, 20, 20]).all() and (m.colors[blue] == [20, 20, 200]).all()
    # normals and faces point to the observed side (-z)
    assert (m.normals[:, 2] < -0.99).all()
    v = m.vertices.astype(np.float64)
    e = np.cross(v[m.faces[:, 1]] - v[m.faces[:, 0]], v[m.faces[:, 2]] - v[m.faces[:, 0]])
    assert (e[:, 2] < 0).all()
    # a watertight sheet: no duplicated vertices at the block seams (every interior edge shared twice)
    edges = np.sort(np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = counts == 1
    assert counts.max() == 2 and boundary.sum() < 0.05 * len(counts)
    ends = m.vertices[uniq[boundary]].mean(axis=1)[:, :2]
    assert (np.abs(ends).max(axis=1) > 0.28).all()  # the only open edges are the sheet's rim


def test_sheets_of_one_noisy_surface_make_one_sheet_at_their_mean():
    """Fusion leaves a noisy surface as sheets of surfels a centimetre or two apart (a measurement
    outside every surfel's gate starts a new one). The mesh must be one sheet at their weighted
    mean, not one per sheet: here two sheets 2.2 cm apart (more than a voxel, less than the band)."""
    z = 1.0037
    a, b = _plane_cloud(z=z - 0.011), _plane_cloud(z=z + 0.011)
    both = SurfelCloud(*(np.concatenate([x, y]) for x, y in zip(
        (a.positions, a.normals, a.colors, a.radii, a.confidences),
        (b.positions, b.normals, b.colors, b.radii, b.confidences))))
    one = mesh_from_surfels(_plane_cloud(z=z), voxel_m=0.01)
    m = mesh_from_surfels(both, voxel_m=0.01)
    assert np.abs(m.vertices[:, 2] - z).max() < 1e-3
    assert abs(len(m.faces) - len(one.faces)) < 0.02 * len(one.faces)


def test_no_face_bridges_a_hole():
    hole = 0.05  # a 10 cm square hole, 10 voxels wide
    m = mesh_from_surfels(_plane_cloud(hole=hole), voxel_m=0.01)
    c = m.vertices[m.faces].mean(axis=1)
    inside = (np.abs(c[:, 0]) < hole - 0.02) & (np.abs(c[:, 1]) < hole - 0.02)
    assert not inside.any()
    # the rest of the plane is meshed right up to about one voxel from the hole's edge
    ring = (np.abs(c[:, 0]) < hole + 0.03) & (np.abs(c[:, 1]) < hole + 0.03) & ~inside
    assert ring.sum() > 100


def test_fused_room_mesh_is_on_the_true_surface(room, intr, scene):
    m = SurfelMap(intr, FusionConfig(stride=1, stable_confidence=0.5))
    for k, yaw in enumerate((0, 20, 40, 60, 80, 100)):
        T = scene.yaw_pose(yaw, (0.1, 0.0, 0.2))
        depth, color, _ = room.render(T, intr)
        for j in range(2):
            m.integrate(depth, color, T, float(2 * k + j), 2 * k + j)
    cloud = m.export()
    mesh = mesh_from_surfels(cloud, voxel_m=0.02)
    d = room.distance_to_surface(mesh.vertices)
    assert len(mesh.faces) > 5000
    assert np.median(d) < 0.003 and np.percentile(d, 95) < 0.015
    # the vertex colours are the room's colours there (smooth texture)
    truth = room.colour(mesh.vertices.astype(np.float64)).astype(int)
    assert np.median(np.abs(mesh.colors.astype(int) - truth)) < 8


def test_mesh_errors():
    with pytest.raises(MeshError, match="no surfels"):
        mesh_from_surfels(_plane_cloud(hole=1.0))
    with pytest.raises(MeshError, match="voxel size 0 m"):
        mesh_from_surfels(_plane_cloud(), voxel_m=0.0)


def test_mesh_ply_loads_in_trimesh_and_open3d(tmp_path):
    import trimesh

    m = mesh_from_surfels(_plane_cloud(size=0.3), voxel_m=0.01)
    write_mesh_ply(tmp_path / "m.ply", m.vertices, m.faces, m.colors, m.normals, comment="test")
    t = trimesh.load(tmp_path / "m.ply", process=False)
    assert np.allclose(t.vertices, m.vertices) and np.array_equal(t.faces, m.faces)
    assert np.array_equal(t.visual.vertex_colors[:, :3], m.colors)
    o3d = pytest.importorskip("open3d")
    o = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    assert np.array_equal(np.asarray(o.triangles), m.faces)
    assert np.allclose(np.asarray(o.vertex_colors) * 255, m.colors, atol=0.5)
    assert np.allclose(np.asarray(o.vertex_normals), m.normals, atol=1e-6)


def test_mesh_cli_writes_a_mesh_and_reports_bad_input_in_one_line(cli, tmp_path):
    import trimesh

    write_surfel_ply(tmp_path / "map.ply", _plane_cloud(size=0.3))
    r = cli("mesh", tmp_path / "map.ply", "-o", tmp_path / "mesh.ply")
    assert r.code == 0, r.stderr
    assert "faces" in r.stdout and len(trimesh.load(tmp_path / "mesh.ply", process=False).faces) > 500
    write_surfel_ply(tmp_path / "empty.ply", _plane_cloud(hole=1.0))
    (tmp_path / "junk.ply").write_text("not a ply\n")
    for args, message in [
        ((tmp_path / "missing.ply", "-o", tmp_path / "a.ply"), "missing.ply: cannot read PLY"),
        ((tmp_path / "junk.ply", "-o", tmp_path / "a.ply"), "junk.ply: not a PLY file"),
        ((tmp_path / "empty.ply", "-o", tmp_path / "a.ply"), "empty.ply: the map has no surfels to mesh"),
        ((tmp_path / "map.ply", "-o", tmp_path / "a.ply", "--voxel", "-1"), "--voxel -1: the voxel size must be in"),
        ((tmp_path / "map.ply", "-o", tmp_path / "map.ply"), "would overwrite the input"),
    ]:
        r = cli("mesh", *args)
        lines = r.stderr.strip().splitlines()
        assert r.code == 1 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], (args, r.stderr)
    assert not (tmp_path / "a.ply").exists()
