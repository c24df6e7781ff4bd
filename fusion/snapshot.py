"""Saving and restoring a session's map: ``snapshot(recon)`` gives arrays only (what the service writes
to ``--data-dir``), ``restore(recon, state)`` loads them into a fresh ``Reconstruction``."""

from __future__ import annotations

import numpy as np

from fusion.volume import TSDFVolume


def snapshot(recon) -> dict[str, np.ndarray]:
    """Everything needed to continue later: fused volumes, trajectory, counts, the answers' poses
    (arrays only). The caller holds the map lock."""
    out = {
        "scale": np.array(recon.scale if recon.scale is not None else np.nan),
        "poses": np.array(recon.poses).reshape(-1, 4, 4),
        "frames": np.array(recon.frames, np.int64),
        "counts": np.array(
            [recon.counts["tracked"], recon.counts["lost"], recon.counts["rejected"], recon.counts["skipped"]], np.int64
        ),
        "segments": np.array(len(recon.volumes)),
        "view_poses": np.array([T for T, _ in recon.outgoing.views]).reshape(-1, 4, 4),
        "view_depths": np.array([d for _, d in recon.outgoing.views], np.float16)
        if recon.outgoing.views
        else np.zeros((0, 1, 1), np.float16),
    }
    if recon.refiner is not None:  # the answers' poses (``trajectory``)
        log = list(recon.live.log)
        out["answer_frames"] = np.array([i for i, _, _ in log], np.int64)
        out["answer_motions"] = np.array([m if m is not None else np.full((4, 4), np.nan) for _, m, _ in log]).reshape(
            -1, 4, 4
        )
        out["answer_tracked"] = np.array([t for _, _, t in log], bool)
        out["refined_frames"] = np.array(list(recon.live.refined_poses), np.int64)
        out["refined_poses"] = np.array(list(recon.live.refined_poses.values())).reshape(-1, 4, 4)
    for k, vol in enumerate(recon.volumes):
        keys, values = vol.all_blocks()
        out[f"seg{k}_keys"] = keys
        for name, v in zip(("tsdf", "weight", "color"), values):
            out[f"seg{k}_{name}"] = v
    return out


def restore(recon, state: dict[str, np.ndarray]) -> bool:
    """Load a ``snapshot`` into a fresh Reconstruction (same camera and config): its map, trajectory,
    counts and the answers' poses. False when nothing had been integrated."""
    scale = float(state["scale"])
    if not np.isfinite(scale):
        return False
    recon.depth_scale.restore(scale)
    recon.poses = [p for p in np.asarray(state["poses"])]
    recon.frames = [int(i) for i in state["frames"]]
    recon.counts.update(zip(("tracked", "lost", "rejected", "skipped"), (int(c) for c in state["counts"])))
    if "view_poses" in state:  # snapshots from before the free-space grid have none
        recon.outgoing.views = list(zip(np.asarray(state["view_poses"]), np.asarray(state["view_depths"])))
    count = int(state["segments"])
    used = sum(len(state[f"seg{k}_keys"]) for k in range(count))
    for k in range(count):
        # the last segment goes on growing: it gets the rest of the budget up front, as a first one does
        last = k == count - 1 and recon.cfg.volume.preallocate
        vol = TSDFVolume(
            recon.cfg.volume,
            scale,
            budget=recon.cfg.volume.max_blocks - used + len(state[f"seg{k}_keys"]) if last else None,
            preallocate=last,
            mm_per_unit=recon.units()[0],
        )
        vol.load_blocks(state[f"seg{k}_keys"], [state[f"seg{k}_{n}"] for n in ("tsdf", "weight", "color")])
        recon.volumes.append(vol)
    if "answer_frames" in state:
        motions = np.asarray(state["answer_motions"])
        recon.live.log = [
            (int(i), None if np.isnan(m).any() else m, bool(t))
            for i, m, t in zip(state["answer_frames"], motions, state["answer_tracked"])
        ]
        recon.live.refined_poses = {
            int(i): T for i, T in zip(state["refined_frames"], np.asarray(state["refined_poses"]))
        }
    else:  # a snapshot of a session that fused every frame in order
        recon.live.log = [(i, None, True) for i in recon.frames]
        recon.live.refined_poses = dict(zip(recon.frames, recon.poses))
    if recon.poses:
        recon.live.poses.pose = recon.poses[-1]  # deferred answers go on from here
    return True
