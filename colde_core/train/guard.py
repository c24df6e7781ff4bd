"""The collapse guard: training that turns the depth into a constant stops, and nothing is exported.

Self-supervised losses have a trivial minimum: a depth that is the same everywhere (often at the
network's clamp) explains every frame pair a little and no frame well. Fine-tuning on real video
fell into it silently (the smoothness term at zero, the median depth at the clamp). Every
``check_every`` steps the guard reads the depth network's prediction on the batch's target frames
and measures:

- ``spread``: the standard deviation of log depth over each frame, averaged (a tube is far at the
  centre and near at the rim: about 0.5 on the phantom; a constant is 0);
- ``at_clamp``: the share of pixels within 2% (in log depth) of the network's depth range's ends;
- ``photo``: in a self-supervised stage, the photometric error of the steps since the last check
  (``photometric``), the error the depth and pose explain the video with.

A collapse is the spread falling under ``min_spread_ratio`` of what the stage started with, more
than ``max_at_clamp`` of the pixels at the clamp when the stage started with few there, or the
photometric error rising over ``max_photo_ratio`` times its first reading, on ``patience`` checks
in a row.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class GuardConfig:
    """When a training stage counts as collapsed."""

    enabled: bool = True
    check_every: int = 5
    """Steps between checks (each a forward pass of the depth network without gradients)."""
    min_spread_ratio: float = 0.25
    """Collapsed when the depth's spread falls under this share of the stage's starting spread."""
    max_at_clamp: float = 0.5
    """Collapsed when more than this share of the pixels sit at the depth range's ends."""
    max_photo_ratio: float = 1.5
    """Collapsed when the photometric error rises above this many times its first reading."""
    patience: int = 2
    """Checks in a row that must say collapsed before the stage stops."""


class CollapseError(RuntimeError):
    """A stage collapsed: the message names what; the last checkpoint before it is kept."""


def depth_stats(depth: torch.Tensor, min_depth: float, max_depth: float) -> dict[str, float]:
    """``spread`` and ``at_clamp`` (see the module's docstring) of depth (B, 1, H, W)."""
    d = depth.detach().float().clamp_min(1e-6)
    log = d.log()
    spread = float(log.flatten(1).std(dim=1).mean())
    lo, hi = float(torch.log(torch.tensor(min_depth))), float(torch.log(torch.tensor(max_depth)))
    band = 0.02 * (hi - lo)  # in log depth: the range spans three orders of magnitude
    at_clamp = float(((log <= lo + band) | (log >= hi - band)).float().mean())
    return {"spread": spread, "at_clamp": at_clamp, "median": float(d.median())}


class CollapseGuard:
    """Watches one stage: ``check(step, depth)`` every ``check_every`` steps; raises CollapseError."""

    def __init__(self, cfg: GuardConfig, stage: str, min_depth: float, max_depth: float) -> None:
        self.cfg, self.stage = cfg, stage
        self.min_depth, self.max_depth = min_depth, max_depth
        self.start: dict[str, float] | None = None
        self.last: dict[str, float] | None = None
        self.strikes = 0
        self._photo: list[float] = []  # the photometric errors since the last check

    def photometric(self, value: float) -> None:
        """One step's photometric error (a self-supervised stage's ``photo`` term)."""
        self._photo.append(float(value))

    def due(self, step: int) -> bool:
        return self.cfg.enabled and step % self.cfg.check_every == 0

    def check(self, step: int, depth: torch.Tensor) -> dict[str, float]:
        stats = depth_stats(depth, self.min_depth, self.max_depth)
        if self._photo:
            stats["photo"] = sum(self._photo) / len(self._photo)
            self._photo = []
        if self.start is None:
            self.start = stats
        elif "photo" in stats and "photo" not in self.start:
            self.start["photo"] = stats["photo"]  # the first check has seen no step yet
        self.last = stats
        why = self.collapse(stats)
        self.strikes = self.strikes + 1 if why else 0
        if why and self.strikes >= self.cfg.patience:
            raise CollapseError(
                f"stage {self.stage} collapsed at step {step}: {why} (depth median {stats['median']:.2f}); "
                "stopped, the last checkpoint before it kept, nothing exported. Lower the learning rate, or "
                "start from a model closer to this video (docs/training.md)"
            )
        return stats

    def collapse(self, stats: dict[str, float]) -> str:
        """Why ``stats`` read as collapsed, or ""."""
        start = self.start["spread"] if self.start else stats["spread"]
        if stats["spread"] < self.cfg.min_spread_ratio * start:
            return f"the depth's spread fell from {start:.3f} to {stats['spread']:.3f} (a constant depth)"
        started = self.start["at_clamp"] if self.start else 0.0
        if stats["at_clamp"] > self.cfg.max_at_clamp and started < self.cfg.max_at_clamp / 2:
            # a network that starts at its clamp (random weights) has no depth to lose yet
            return f"{100 * stats['at_clamp']:.0f}% of the pixels at the depth range's ends (from {100 * started:.0f}%)"
        first = self.start.get("photo") if self.start else None
        if first and stats.get("photo", 0.0) > self.cfg.max_photo_ratio * first:
            rose = f"the photometric error rose from {first:.4f} to {stats['photo']:.4f}"
            return rose + " (the depth and pose no longer explain the video)"
        return ""
