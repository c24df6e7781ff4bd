"""The live motion by direct alignment (``fusion.direct``) against PoseNet's, on phantom clips.

    .venv/bin/python benchmarks/investigations/direct_motion.py data/phantom/val/seed-2000 [...]

Every fifth frame is a frame with depth (the shipped model's, median-scaled to the truth); the
motion to each of the next three frames is found by aligning it onto them from no motion, and
PoseNet's motions are chained over the same frames (its translation brought to the truth's scale
at its best, so that only its direction and rotation count). Printed per clip: the median
translation error as a share of the true displacement, the median rotation error, and each
method's time per call.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from colde_core.geometry import invert_pose  # noqa: E402
from colde_core.inference import ModelFolder  # noqa: E402
from colde_core.readers import open_sequence  # noqa: E402
from fusion.cli import default_model_path  # noqa: E402
from fusion.direct import align  # noqa: E402
from fusion.tracking import rotation_deg  # noqa: E402


def errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    step = float(np.linalg.norm(truth[:3, 3]))
    return float(np.linalg.norm(T[:3, 3] - truth[:3, 3])) / step, rotation_deg(T[:3, :3].T @ truth[:3, :3])


def run_clip(path: str, model: ModelFolder) -> dict[str, list]:
    seq = open_sequence(path)
    K = seq.intrinsics.K
    frames = [seq[i] for i in range(min(len(seq), 120))]
    out: dict[str, list] = {"direct": [], "posenet": [], "direct_ms": [], "posenet_ms": []}
    for i in range(0, len(frames) - 4, 5):
        ref = frames[i]
        depth, _ = model.predict(ref.rgb, normals=False)
        depth = depth * np.median(ref.depth_mm[ref.depth_mm > 0]) / np.median(depth[depth > 0])
        chain, prev = np.eye(4), ref
        for k in range(1, 4):
            cur = frames[i + k]
            truth = invert_pose(cur.T_world_cam) @ ref.T_world_cam
            t0 = time.perf_counter()
            step = model.predict_pose(prev.rgb, cur.rgb)
            out["posenet_ms"].append(1000 * (time.perf_counter() - t0))
            chain, prev = step @ chain, cur
            t0 = time.perf_counter()
            found = align(depth, ref.rgb, cur.rgb, K, np.eye(4)).T_cur_ref
            out["direct_ms"].append(1000 * (time.perf_counter() - t0))
            out["direct"].append(errors(found, truth))
            c = chain[:3, 3]
            scaled = chain.copy()
            scaled[:3, 3] = c * (np.dot(c, truth[:3, 3]) / max(float(np.dot(c, c)), 1e-12))
            out["posenet"].append(errors(scaled, truth))
    return out


def main() -> int:
    model = ModelFolder(default_model_path(), normals=False, threads=1)
    print("| clip | direct: translation / step, rotation | PoseNet (best scale) | ms a call: direct, PoseNet |")
    print("|---|---|---|---|")
    for path in sys.argv[1:]:
        r = run_clip(path, model)
        d, p = np.array(r["direct"]), np.array(r["posenet"])
        print(
            f"| {Path(path).name} | {np.median(d[:, 0]):.2f}, {np.median(d[:, 1]):.2f} deg | "
            f"{np.median(p[:, 0]):.2f}, {np.median(p[:, 1]):.2f} deg | "
            f"{np.median(r['direct_ms']):.1f}, {np.median(r['posenet_ms']):.1f} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
