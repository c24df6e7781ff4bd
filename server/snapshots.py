"""A session's snapshot in ``--data-dir/sessions/<id>/``: ``state.npz`` (the map, arrays only),
``holes.json`` and ``session.json`` (camera, counts, owner), each written to a temporary file and
moved into place, so a reader never sees half a file."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def write_snapshot(folder: Path, state: dict[str, np.ndarray], meta: dict, report: dict) -> None:
    """Write the three files atomically; ``folder`` exists."""
    tmp = folder / "state.tmp.npz"
    np.savez(tmp, **state)
    os.replace(tmp, folder / "state.npz")
    for name, value in (("holes.json", report), ("session.json", meta)):
        t = folder / (name + ".tmp")
        t.write_text(json.dumps(value))
        os.replace(t, folder / name)


def read_snapshot(folder: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(session.json's object, state.npz's arrays)."""
    meta = json.loads((folder / "session.json").read_text())
    with np.load(folder / "state.npz") as z:
        state = {k: z[k] for k in z.files}
    return meta, state
