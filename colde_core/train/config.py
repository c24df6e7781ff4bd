"""Typed training configuration: one dataclass per component, composed in TrainConfig.

A config file is JSON with the same nesting (``{"loss": {"alpha": 0.85}, "stages": [...]}``);
an unknown key is an error naming it. Defaults are the paper's (Implementation Details).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from colde_core import configio
from colde_core.overrides import nested
from colde_core.train.guard import GuardConfig


@dataclass
class ModelConfig:
    min_depth: float = 0.1
    """Depth of disparity 1 (network units; relative, scale-consistent)."""
    max_depth: float = 100.0
    """Depth of disparity 0."""
    scales: tuple[int, ...] = (0, 1, 2, 3)
    """Decoder output scales the losses are computed on (upsampled to the input size)."""
    encoder_weights: str | None = None
    """Optional local torchvision resnet18 state dict (ImageNet) for both encoders."""


@dataclass
class LossConfig:
    alpha: float = 0.85
    """SSIM weight of Eq. 2 and 3 (the paper's and monodepth2's)."""
    use_feature: bool = True
    """Feature-similarity objective (Eq. 3)."""
    use_depth: bool = True
    """Depth consistency (Eq. 4)."""
    use_normal: bool = True
    """Normal consistency (Eq. 5)."""
    use_orthogonality: bool = True
    """Depth-normal orthogonality (Eq. 6-7)."""
    use_smoothness: bool = True
    """Edge-aware smoothness on target and source depths."""
    auto_mask: bool = True
    """monodepth2's auto-mask."""
    specular_mask: bool = True
    """Mask out bright, unsaturated (specular) pixels."""
    valid_mask: bool = True
    """Mask out pixels that project outside the source view."""
    specular_value_min: float = 0.9
    """A pixel is specular when its HSV value is at least this ..."""
    specular_saturation_max: float = 0.25
    """... and its saturation at most this."""


@dataclass
class StageConfig:
    name: str
    epochs: float
    lr: float
    lambdas: tuple[float, float, float, float, float]
    """(l1 feature, l2 depth, l3 normal, l4 orthogonality, l5 smoothness) of Eq. 9."""
    train: tuple[str, ...]
    """Modules trained: any of encoder, depth_decoder, normal_decoder, pose."""
    warmup: float = 0.0
    """Share of the stage's steps over which l1-l4 rise linearly from 0 to their values, so the
    photometric term shapes depth and pose first. From random weights, the feature and depth
    consistency terms are otherwise met by a flat depth map and little motion (see docs/ablation.md)."""
    supervised: bool = False
    """Train on the data's ground truth (depth, normals, pose; ``supervised.py``) instead of the
    paper's self-supervised loss; ``lambdas`` are then unused and ``truth`` weighs the terms."""
    truth: tuple[float, float, float, float] = (1.0, 0.5, 1.0, 1.0)
    """Weights of a supervised stage: (scale-invariant depth, gradient matching, normal angle, pose)."""
    edges: float = 0.0
    """Weight of a supervised stage's depth error on the truth's depth edges (the folds' steps)."""
    anchor: float = 0.0
    """Weight of the depth's scale-invariant distance from the starting model's own prediction
    (``colde_core/train/finetune.py``; fine-tuning from ``--init``): 0 leaves the depth free."""
    augment: bool = False
    """Colour jitter (the same for a sample's three frames): brightness, contrast, saturation, gains, gamma."""


def pretrain_stage(epochs: float = 4.0) -> StageConfig:
    """Supervised pre-training on the phantom's truth, every module, with colour jitter."""
    return StageConfig(
        "0-supervised",
        epochs,
        2e-4,
        (0.0, 0.0, 0.0, 0.0, 0.0),
        ("encoder", "depth_decoder", "normal_decoder", "pose"),
        supervised=True,
        augment=True,
    )


def paper_stages() -> list[StageConfig]:
    return [
        StageConfig(
            "1-depth-pose", 20, 1e-4, (0.1, 0.1, 0.0, 0.0, 0.01), ("encoder", "depth_decoder", "pose"), warmup=0.5
        ),
        StageConfig("2-normal", 20, 1e-4, (0.1, 0.1, 0.1, 0.5, 0.01), ("normal_decoder",)),
        StageConfig(
            "3-finetune",
            10,
            1e-5,
            (0.1, 0.1, 0.005, 0.001, 0.01),
            ("encoder", "depth_decoder", "normal_decoder", "pose"),
        ),
    ]


@dataclass
class TrainConfig:
    height: int = 224
    width: int = 288
    batch_size: int = 8
    frame_gap: int = 1
    """Source frames are t - gap and t + gap."""
    min_motion: float = 0.0
    """Frame pairs chosen by their motion: the mean absolute difference of a target's grey image
    from each source's (at 32 x 40, each divided by its mean brightness) must be at least this, the
    gap widened in steps of ``frame_gap`` up to ``max_gap`` until it is, else the target skipped (a
    scope at rest carries no parallax). 0: every frame at ``frame_gap``."""
    max_gap: int = 8
    """The widest gap ``min_motion`` may choose (unused without it)."""
    max_fov_deg: float | None = None
    """Frames of a lens wider than this (horizontally) are undistorted to a pinhole of this field of view, the centre
    of their view, as colde-reconstruct and the service undistort them for a model
    (``fusion.config.ReconConfig.max_fov_deg``); model.json then records that pinhole."""
    seed: int = 0
    max_steps: int | None = None
    """Cap on total steps, shared among stages in proportion to their epochs."""
    checkpoint_every: int = 200
    log_every: int = 1
    num_workers: int = 0
    device: str = "auto"
    """auto (CUDA when present), cpu, cuda or cuda:N."""
    precision: str = "fp32"
    """fp32, or bf16: the networks' forward passes under bfloat16 autocast (CPUs with AMX or
    AVX512-BF16, recent GPUs), losses and geometry in float32."""
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    stages: list[StageConfig] = field(default_factory=paper_stages)
    guard: GuardConfig = field(default_factory=GuardConfig)
    """The collapse guard (``colde_core/train/guard.py``): a stage whose depth turns constant stops."""

    def validate(self) -> None:
        for name in ("height", "width"):
            v = getattr(self, name)
            if v < 32 or v % 32:
                raise ValueError(f"{name} must be a positive multiple of 32 (the encoder downsamples 32x), got {v}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {self.batch_size}")
        if self.frame_gap < 1:
            raise ValueError(f"frame_gap must be at least 1, got {self.frame_gap}")
        if not 0.0 <= self.min_motion < 1.0:
            raise ValueError(f"min_motion is a mean relative grey difference in [0, 1), got {self.min_motion}")
        if self.min_motion > 0 and self.max_gap < self.frame_gap:
            raise ValueError(f"max_gap ({self.max_gap}) must be at least frame_gap ({self.frame_gap})")
        if self.max_fov_deg is not None and not 10 <= self.max_fov_deg < 180:
            raise ValueError(f"max_fov_deg must be degrees in [10, 180) or null, got {self.max_fov_deg}")
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {self.precision!r}")
        if not self.stages:
            raise ValueError("stages must not be empty")
        modules = {"encoder", "depth_decoder", "normal_decoder", "pose"}
        for s in self.stages:
            bad = set(s.train) - modules
            if bad:
                raise ValueError(f"stage {s.name}: unknown modules {sorted(bad)}; choose from {sorted(modules)}")
            if len(s.lambdas) != 5:
                raise ValueError(f"stage {s.name}: lambdas must have 5 values (l1..l5), got {len(s.lambdas)}")
            if s.anchor < 0:
                raise ValueError(f"stage {s.name}: anchor is a loss weight, at least 0, got {s.anchor}")
            if not 0.0 <= s.warmup <= 1.0:
                raise ValueError(f"stage {s.name}: warmup is a share of the stage's steps, in [0, 1], got {s.warmup}")


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> TrainConfig:
    """Defaults, then the file, then command-line overrides (dotted keys allowed: ``loss.alpha``;
    a None value is left out), through the settings loader shared with the reconstruction
    (``colde_core.configio``)."""
    data = configio.read_json(path) if path is not None else {}
    data = configio.merged(data, nested({k: v for k, v in (overrides or {}).items() if v is not None}))
    cfg = configio.from_dict(TrainConfig, data, str(path) if path else "config")
    cfg.validate()
    return cfg


def config_to_json(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)
