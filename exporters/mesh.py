"""Artifacts out: mesh -> PLY / OBJ / GLB bytes, hole report -> JSON, trajectory -> TUM text."""

from __future__ import annotations

import json

import numpy as np
import trimesh

from colde_core.geometry import format_tum_line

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


def trajectory_text(frames, poses) -> str:
    """TUM lines ``index tx ty tz qx qy qz qw`` (T_world_cam), readable by evo."""
    return "".join(format_tum_line(i, T) + "\n" for i, T in zip(frames, poses))


def holes_json(report) -> str:
    return json.dumps(report.to_json(), indent=2)
