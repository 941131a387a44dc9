"""``directfusion mesh MAP.ply -o MESH.ply [--voxel 0.01]``: a triangle mesh with vertex colours on the
surfels' surface (sparse TSDF of the surfels + scikit-image's marching cubes, :mod:`directfusion.surfel.mesh`).

The mesh is binary PLY (vertex positions, normals, RGB colours; triangles), which MeshLab, Open3D,
trimesh and Blender read.
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from directfusion.cli import common
from directfusion.io.atomic import check_output_file
from directfusion.io.ply import read_surfel_ply, write_mesh_ply

__all__ = ["command", "write_mesh"]


def write_mesh(cloud, out: Path, voxel_m: float, source: str = "") -> dict:
    """Mesh ``cloud`` and write it to ``out``; returns counts and the time taken (also used by
    ``reconstruct --mesh``)."""
    from directfusion.surfel.mesh import mesh_from_surfels  # OpenCV: on use, not at CLI start-up

    t0 = time.perf_counter()
    mesh = mesh_from_surfels(cloud, voxel_m)
    seconds = time.perf_counter() - t0
    write_mesh_ply(out, mesh.vertices, mesh.faces, mesh.colors, mesh.normals,
                   comment=f"directfusion mesh, {voxel_m:g} m voxels" + (f", of {source}" if source else ""))
    return {"vertices": len(mesh.vertices), "faces": len(mesh.faces), "voxel_m": voxel_m, "seconds": seconds}


def command(
    map_ply: Path = typer.Argument(..., metavar="MAP.ply", help="Surfel map (map.ply written by fuse or reconstruct)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output mesh (binary PLY with vertex colours)."),
    voxel: float = typer.Option(0.01, "--voxel", help="TSDF voxel size in metres (about the size of a face)."),
) -> None:
    # the stage (OpenCV) is imported here, not at the top, so that building the command table stays cheap
    from directfusion.surfel.mesh import MeshError

    if not 5e-4 < voxel <= 1.0:  # before reading the map: the option, not the map, is wrong
        raise MeshError(f"--voxel {voxel:g}: the voxel size must be in (0.0005, 1] m")
    check_output_file(out, inputs=[map_ply])
    cloud = read_surfel_ply(map_ply)
    try:
        info = write_mesh(cloud, out, voxel, source=map_ply.name)
    except MeshError as e:
        if e.path is not None:
            raise
        raise MeshError(str(e), map_ply) from None  # name the map it could not mesh
    common.print_summary(f"mesh: {map_ply}", [
        ("surfels", len(cloud)),
        ("voxel", f"{voxel:g} m"),
        ("vertices", info["vertices"]),
        ("faces", info["faces"]),
        ("time", f"{info['seconds']:.1f} s"),
        (f"written: {out}", ""),
    ])
