"""A picture of a sequence: frames, depth and normals side by side, for people to look at."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colde_core.readers import open_sequence


def colorize_depth(depth_mm: np.ndarray, max_mm: float = 100.0) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 RGB (turbo, near = blue); unknown depth is black."""
    d = np.clip(depth_mm / max_mm, 0.0, 1.0)
    rgb = cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[depth_mm <= 0] = 0
    return rgb


def colorize_normals(normals: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals -> (H, W, 3) uint8 RGB as (n + 1) / 2; missing normals are black."""
    rgb = ((np.clip(normals, -1, 1) + 1.0) * 127.5).astype(np.uint8)
    rgb[np.all(normals == 0, axis=-1)] = 0
    return rgb


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def write_preview(sequence_dir: str | Path, out: str | Path | None = None, rows: int = 3) -> Path:
    """Write ``preview.png`` (rows of frame | depth | normals) and return its path."""
    seq = open_sequence(sequence_dir)
    out = Path(out) if out else Path(sequence_dir) / "preview.png"
    picks = np.linspace(0, len(seq) - 1, min(rows, len(seq))).round().astype(int)
    lines = []
    for i in picks:
        f = seq[int(i)]
        tiles = [_label(f.rgb, f"frame {i}")]
        if f.depth_mm is not None:
            tiles.append(_label(colorize_depth(f.depth_mm), "depth 0-100 mm"))
        if f.normals is not None:
            tiles.append(_label(colorize_normals(f.normals), "normals (camera)"))
        lines.append(np.hstack(tiles))
    cv2.imwrite(str(out), cv2.cvtColor(np.vstack(lines), cv2.COLOR_RGB2BGR))
    return out
