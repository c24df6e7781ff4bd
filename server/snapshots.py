"""A session's snapshot in ``--data-dir/sessions/<id>/``: ``state.npz`` (the map, arrays only),
``holes.json`` and ``session.json`` (camera, counts, owner), each written to a temporary file and
moved into place, so a reader never sees half a file."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def write_snapshot(folder: Path, state: dict[str, np.ndarray], meta: dict, report: dict) -> None:
    """Write the three files atomically; ``folder`` exists. A write that fails (a full disk) leaves
    the last complete snapshot as it was and no temporary file behind, and raises."""
    temporary = [folder / "state.tmp.npz", folder / "holes.json.tmp", folder / "session.json.tmp"]
    try:
        np.savez(temporary[0], **state)
        os.replace(temporary[0], folder / "state.npz")
        for name, value, t in (("holes.json", report, temporary[1]), ("session.json", meta, temporary[2])):
            t.write_text(json.dumps(value))
            os.replace(t, folder / name)
    except BaseException:
        for t in temporary:
            t.unlink(missing_ok=True)
        raise


def read_snapshot(folder: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(session.json's object, state.npz's arrays)."""
    meta = json.loads((folder / "session.json").read_text())
    with np.load(folder / "state.npz") as z:
        state = {k: z[k] for k in z.files}
    return meta, state
