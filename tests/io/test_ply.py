"""Surfel maps as binary PLY: our reader, trimesh and Open3D see every field."""

from __future__ import annotations

import numpy as np
import pytest

from directfusion.errors import InputError
from directfusion.io.ply import SURFEL_DTYPE, SurfelCloud, read_surfel_ply, write_surfel_ply


def cloud(n=257, seed=0):
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return SurfelCloud(
        positions=rng.normal(size=(n, 3)).astype(np.float32),
        normals=nrm,
        colors=rng.integers(0, 256, (n, 3), dtype=np.uint8),
        radii=rng.uniform(0.001, 0.02, n).astype(np.float32),
        confidences=rng.uniform(0, 50, n).astype(np.float32),
    )


@pytest.fixture
def ply(tmp_path):
    c = cloud()
    write_surfel_ply(tmp_path / "map.ply", c, comment="test map\nsecond")
    return tmp_path / "map.ply", c


def test_header_layout_and_own_round_trip(ply):
    path, c = ply
    data = path.read_bytes()
    header = data[: data.index(b"end_header\n")].decode().splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    assert "comment test map" in header and "comment second" in header and f"element vertex {len(c)}" in header
    assert [h for h in header if h.startswith("property")] == [
        "property float x", "property float y", "property float z",
        "property float nx", "property float ny", "property float nz",
        "property uchar red", "property uchar green", "property uchar blue",
        "property float radius", "property float confidence"]
    assert len(data) == data.index(b"end_header\n") + len(b"end_header\n") + len(c) * SURFEL_DTYPE.itemsize
    back = read_surfel_ply(path)
    for f in ("positions", "normals", "colors", "radii", "confidences"):
        assert np.array_equal(getattr(back, f), getattr(c, f)), f


def test_trimesh_reads_every_field(ply):
    import trimesh

    path, c = ply
    pc = trimesh.load(path, process=False)
    assert np.array_equal(np.asarray(pc.vertices, np.float32), c.positions)
    assert np.array_equal(np.asarray(pc.colors)[:, :3], c.colors)
    attrs = pc.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    assert attrs is not None
    for k, want in (("nx", c.normals[:, 0]), ("ny", c.normals[:, 1]), ("nz", c.normals[:, 2]),
                    ("radius", c.radii), ("confidence", c.confidences)):
        assert np.array_equal(attrs[k], want), k


def test_open3d_reads_every_field(ply):
    o3d = pytest.importorskip("open3d")
    path, c = ply
    pcd = o3d.t.io.read_point_cloud(str(path))
    pt = pcd.point
    assert np.array_equal(pt.positions.numpy(), c.positions)
    np.testing.assert_allclose(pt.normals.numpy(), c.normals, atol=0)
    colors = pt.colors.numpy()
    assert np.array_equal(colors if colors.dtype == np.uint8 else np.rint(colors * 255).astype(np.uint8), c.colors)
    assert np.array_equal(pt["radius"].numpy().reshape(-1), c.radii)
    assert np.array_equal(pt["confidence"].numpy().reshape(-1), c.confidences)
    legacy = o3d.io.read_point_cloud(str(path))
    assert np.allclose(np.asarray(legacy.points), c.positions) and legacy.has_normals() and legacy.has_colors()


def test_empty_cloud_and_bad_files(tmp_path, ply):
    empty = SurfelCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                        np.zeros(0, np.float32), np.zeros(0, np.float32))
    write_surfel_ply(tmp_path / "e.ply", empty)
    assert len(read_surfel_ply(tmp_path / "e.ply")) == 0
    path, _ = ply
    data = path.read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-100])
    with pytest.raises(InputError, match=r"t\.ply: truncated PLY: 257 vertices announced, \d+ present"):
        read_surfel_ply(tmp_path / "t.ply")
    (tmp_path / "x.ply").write_bytes(b"not a ply")
    with pytest.raises(InputError, match="not a PLY file"):
        read_surfel_ply(tmp_path / "x.ply")
    (tmp_path / "a.ply").write_bytes(data.replace(b"binary_little_endian", b"ascii"))
    with pytest.raises(InputError, match="expected a binary little-endian PLY"):
        read_surfel_ply(tmp_path / "a.ply")
    (tmp_path / "p.ply").write_bytes(data.replace(b"property float radius", b"property float radios"))
    with pytest.raises(InputError, match="are not the surfel layout"):
        read_surfel_ply(tmp_path / "p.ply")
    with pytest.raises(InputError, match="cannot read PLY"):
        read_surfel_ply(tmp_path / "missing.ply")
