"""Meshes out: PLY / OBJ / GLB bytes. (Trajectories: ``colde_core.tum``; hole reports:
``HoleReport.to_json``.)"""

from __future__ import annotations

import numpy as np
import trimesh

MESH_FORMATS = {"ply": "application/octet-stream", "obj": "text/plain", "glb": "model/gltf-binary"}


def mesh_bytes(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None = None, fmt: str = "ply") -> bytes:
    """Binary PLY (default), OBJ or GLB of a vertex-coloured triangle mesh."""
    if fmt not in MESH_FORMATS:
        raise ValueError(f"mesh format {fmt!r} is not one of {sorted(MESH_FORMATS)}")
    vc = None
    if colors is not None and len(colors) == len(vertices) and len(vertices):
        vc = np.concatenate([np.clip(colors * 255, 0, 255).astype(np.uint8), np.full((len(vertices), 1), 255, np.uint8)], axis=1)
    mesh = trimesh.Trimesh(vertices=np.asarray(vertices, np.float64), faces=np.asarray(triangles, np.int64), vertex_colors=vc, process=False)
    if fmt == "ply":
        return mesh.export(file_type="ply", encoding="binary")
    if fmt == "obj":
        text = mesh.export(file_type="obj")
        return text.encode() if isinstance(text, str) else text
    return trimesh.Scene(mesh).export(file_type="glb")
