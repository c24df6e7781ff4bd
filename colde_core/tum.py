"""The TUM trajectory format, read and written in this one place: one ``index tx ty tz qx qy qz qw``
line per pose (T_world_cam; lengths in the data's units), readable by evo and the TUM tools.
``poses.txt`` of a sequence folder, ``trajectory.txt`` of a reconstruction and the service's
``GET /v1/sessions/{id}/trajectory`` all use it."""

from __future__ import annotations

import numpy as np

from colde_core.geometry import make_pose, matrix_to_quat, quat_to_matrix


def read(path) -> tuple[np.ndarray, np.ndarray]:
    """(indices (N,), poses (N, 4, 4)); errors name the file and line."""
    indices, poses = [], []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != 8:
                raise ValueError(f"{path}:{lineno}: expected 8 values 'index tx ty tz qx qy qz qw', got {len(parts)}")
            try:
                values = [float(p) for p in parts]
            except ValueError as e:
                raise ValueError(f"{path}:{lineno}: not a number ({e})") from None
            indices.append(values[0])
            poses.append(make_pose(quat_to_matrix(np.array(values[4:8])), np.array(values[1:4])))
    return np.array(indices), np.array(poses).reshape(-1, 4, 4)


def line(index: float, T_world_cam: np.ndarray) -> str:
    """One line for a pose; integer indices are written without decimals."""
    t = T_world_cam[:3, 3]
    q = matrix_to_quat(T_world_cam[:3, :3])
    idx = str(int(index)) if float(index).is_integer() else f"{index:.6f}"
    return idx + " " + " ".join(f"{x:.6f}" for x in t) + " " + " ".join(f"{x:.9f}" for x in q)


def text(indices, poses) -> str:
    return "".join(line(i, T) + "\n" for i, T in zip(indices, poses))


def write(path, indices, poses) -> None:
    with open(path, "w") as f:
        f.write(text(indices, poses))
