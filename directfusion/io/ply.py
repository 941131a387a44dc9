"""Surfel maps as binary little-endian PLY.

One ``vertex`` element, properties in this order (CONVENTIONS.md)::

    float x y z nx ny nz; uchar red green blue; float radius confidence

MeshLab, Open3D and trimesh read it as a coloured point cloud with normals; the extra ``radius``
and ``confidence`` properties are kept by trimesh (``vertex_attributes``) and Open3D's tensor API.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from directfusion.errors import InputError
from directfusion.io.atomic import atomic_open

__all__ = ["SurfelCloud", "SURFEL_DTYPE", "write_surfel_ply", "read_surfel_ply", "write_mesh_ply", "MESH_VERTEX_DTYPE"]

SURFEL_DTYPE = np.dtype(
    [
        ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
        ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
        ("red", "u1"), ("green", "u1"), ("blue", "u1"),
        ("radius", "<f4"), ("confidence", "<f4"),
    ]
)
_PLY_TYPES = {"<f4": "float", "u1": "uchar"}


@dataclass
class SurfelCloud:
    """Arrays of a surfel map: positions ``(N, 3)``, normals ``(N, 3)``, colours ``(N, 3)`` uint8,
    radii ``(N,)`` and confidences ``(N,)``, in the world frame."""

    positions: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    radii: np.ndarray
    confidences: np.ndarray

    def __len__(self) -> int:
        return len(self.positions)

    def to_records(self) -> np.ndarray:
        n = len(self.positions)
        rec = np.empty(n, SURFEL_DTYPE)
        for i, k in enumerate("xyz"):
            rec[k] = self.positions[:, i]
            rec["n" + k] = self.normals[:, i]
        for i, k in enumerate(("red", "green", "blue")):
            rec[k] = self.colors[:, i]
        rec["radius"] = self.radii
        rec["confidence"] = self.confidences
        return rec

    @classmethod
    def from_records(cls, rec: np.ndarray) -> "SurfelCloud":
        return cls(
            positions=np.stack([rec["x"], rec["y"], rec["z"]], -1).astype(np.float32),
            normals=np.stack([rec["nx"], rec["ny"], rec["nz"]], -1).astype(np.float32),
            colors=np.stack([rec["red"], rec["green"], rec["blue"]], -1).astype(np.uint8),
            radii=rec["radius"].astype(np.float32),
            confidences=rec["confidence"].astype(np.float32),
        )


def _header(n: int, comment: str | None) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0"]
    if comment:
        lines += [f"comment {c}" for c in comment.splitlines()]
    lines.append(f"element vertex {n}")
    for name in SURFEL_DTYPE.names:
        lines.append(f"property {_PLY_TYPES[SURFEL_DTYPE[name].str.replace('|', '')]} {name}")
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_surfel_ply(path: str | Path, cloud: SurfelCloud, comment: str | None = "directfusion surfel map") -> None:
    """Atomically write ``cloud`` as binary little-endian PLY."""
    rec = cloud.to_records()
    with atomic_open(path, "wb") as f:
        f.write(_header(len(rec), comment))
        f.write(rec.tobytes())


def read_surfel_ply(path: str | Path) -> SurfelCloud:
    """Read a PLY written by :func:`write_surfel_ply` (the exact property layout is checked)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read PLY: {e.strerror or e}", p) from None
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError("not a PLY file", p)
    header = data[: end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InputError("expected a binary little-endian PLY", p)
    n = None
    props = []
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts and parts[0] == "property":
            props.append(parts[-1])
    if n is None or tuple(props) != SURFEL_DTYPE.names:
        raise InputError(f"PLY properties {props} are not the surfel layout {list(SURFEL_DTYPE.names)}", p)
    body = data[end + len(b"end_header\n"):]
    if len(body) < n * SURFEL_DTYPE.itemsize:
        raise InputError(f"truncated PLY: {n} vertices announced, {len(body) // SURFEL_DTYPE.itemsize} present", p)
    rec = np.frombuffer(body, SURFEL_DTYPE, count=n)
    return SurfelCloud.from_records(rec)


#: vertex layout of triangle meshes (``write_mesh_ply``): position, normal, colour
MESH_VERTEX_DTYPE = np.dtype(
    [
        ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
        ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
        ("red", "u1"), ("green", "u1"), ("blue", "u1"),
    ]
)
_FACE_DTYPE = np.dtype([("n", "u1"), ("v", "<i4", (3,))])


def write_mesh_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray,
                   normals: np.ndarray, comment: str | None = None) -> None:
    """Atomically write a triangle mesh as binary little-endian PLY (what MeshLab, Open3D, trimesh
    and Blender read): vertices ``float x y z nx ny nz; uchar red green blue``, faces
    ``list uchar int vertex_indices``.

    Shapes: ``vertices``, ``normals`` ``(V, 3)``, ``colors`` ``(V, 3)`` uint8, ``faces`` ``(F, 3)``
    indices into the vertices.
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    n_v = len(v)
    for name, a, shape in (("vertices", v, (n_v, 3)), ("normals", np.asarray(normals), (n_v, 3)),
                           ("colors", np.asarray(colors), (n_v, 3)), ("faces", f, (len(f), 3))):
        if a.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if len(f) and (f.min() < 0 or f.max() >= n_v):
        raise ValueError("faces: vertex index out of range")
    rec = np.empty(n_v, MESH_VERTEX_DTYPE)
    for i, k in enumerate("xyz"):
        rec[k] = v[:, i]
        rec["n" + k] = np.asarray(normals)[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        rec[k] = np.asarray(colors)[:, i]
    fr = np.empty(len(f), _FACE_DTYPE)
    fr["n"] = 3
    fr["v"] = f
    lines = ["ply", "format binary_little_endian 1.0"]
    if comment:
        lines += [f"comment {c}" for c in comment.splitlines()]
    lines.append(f"element vertex {n_v}")
    lines += [f"property {_PLY_TYPES[MESH_VERTEX_DTYPE[k].str.replace('|', '')]} {k}" for k in MESH_VERTEX_DTYPE.names]
    lines += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    with atomic_open(path, "wb") as fh:
        fh.write(("\n".join(lines) + "\n").encode("ascii"))
        fh.write(rec.tobytes())
        fh.write(fr.tobytes())
