"""Meshes: PLY / OBJ / GLB bytes, the one writer of the mesh files the project hands out.
(Trajectories: ``colde_core.tum``; cameras: ``colde_core.camera``; hole reports: ``HoleReport.to_json``.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

MESH_FORMATS = {"ply": "application/octet-stream", "obj": "text/plain", "glb": "model/gltf-binary"}


def mesh_bytes(
    vertices: np.ndarray,
    triangles: np.ndarray,
    colors: np.ndarray | None = None,
    fmt: str = "ply",
    normals: np.ndarray | None = None,
) -> bytes:
    """Binary PLY (default), OBJ or GLB of a triangle mesh, with vertex colours (0..1) and
    normals when given."""
    if fmt not in MESH_FORMATS:
        raise ValueError(f"mesh format {fmt!r} is not one of {sorted(MESH_FORMATS)}")
    vc = None
    if colors is not None and len(colors) == len(vertices) and len(vertices):
        vc = np.concatenate(
            [np.clip(colors * 255, 0, 255).astype(np.uint8), np.full((len(vertices), 1), 255, np.uint8)], axis=1
        )
    mesh = trimesh.Trimesh(
        vertices=np.asarray(vertices, np.float64),
        faces=np.asarray(triangles, np.int64),
        vertex_colors=vc,
        vertex_normals=None if normals is None else np.asarray(normals, np.float64),
        process=False,
    )
    if fmt == "ply":
        return mesh.export(file_type="ply", encoding="binary", vertex_normal=normals is not None)
    if fmt == "obj":
        text = mesh.export(file_type="obj")
        return text.encode() if isinstance(text, str) else text
    return trimesh.Scene(mesh).export(file_type="glb")


def write_mesh(
    path: str | Path,
    vertices: np.ndarray,
    triangles: np.ndarray,
    colors: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> None:
    """A binary PLY file (the format of colde-reconstruct's and the phantom's mesh.ply)."""
    Path(path).write_bytes(mesh_bytes(vertices, triangles, colors, "ply", normals))


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64, triangles (m, 3) int64) of a PLY/OBJ file, in the file's order
    (the phantom's surveyed.npy is indexed by triangle); a ValueError names the file."""
    v, t, _ = read_coloured_mesh(path)
    return v, t


def read_coloured_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``read_mesh`` and the vertex colours (n, 3) in 0..1, None when the file has none."""
    try:
        mesh = trimesh.load(str(path), process=False, force="mesh")
    except Exception as e:  # trimesh raises many kinds for a bad file
        raise ValueError(f"{path}: not a readable mesh ({e})") from None
    if len(getattr(mesh, "vertices", ())) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), None
    colors = getattr(getattr(mesh, "visual", None), "vertex_colors", None)
    c = (
        np.asarray(colors[:, :3], np.float32) / 255
        if colors is not None and len(colors) == len(mesh.vertices)
        else None
    )
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), c
