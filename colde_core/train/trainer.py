"""The three-stage ColDE schedule: checkpointed, resumable, data-parallel under torchrun."""

from __future__ import annotations

import json
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm import tqdm

from colde_core.camera import camera_fov_deg
from colde_core.train.config import StageConfig, TrainConfig, config_to_json
from colde_core.train.data import TripletDataset, collate
from colde_core.train.finetune import start_depth, starting_model
from colde_core.train.from_onnx import freeze_batch_norm, load_model_folder
from colde_core.train.guard import CollapseGuard
from colde_core.train.networks import DepthNormalNet, PoseNet
from colde_core.train.objective import colde_loss
from colde_core.train.supervised import SupervisedWeights, colour_jitter, supervised_loss
from colde_core.types import Intrinsics

TYPICAL_FRAMES = 32
"""Training frames the exported model's usual depth (model.json ``depth_median``) is read on."""


@dataclass
class Position:
    stage: int = 0
    step: int = 0  # within the stage
    global_step: int = 0


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but no CUDA device is available")
    return torch.device(name)


def ramped_lambdas(stage: StageConfig, step: int, count: int) -> tuple[float, ...]:
    """The stage's (l1, ..., l5) at ``step`` of ``count``: l1-l4 scaled by a linear warm-up over
    the first ``stage.warmup`` share of the stage (1 from then on); l5 (smoothness) never ramps."""
    ramp = min(1.0, (step + 1) / (stage.warmup * count)) if stage.warmup > 0 and count > 0 else 1.0
    *terms, smooth = stage.lambdas
    return (*(ramp * w for w in terms), smooth)


def init_fov_deg(init: str | Path | None) -> float | None:
    """The field of view of the camera an ``--init`` model folder was trained with, or None."""
    meta = Path(init) / "model.json" if init is not None else None
    if meta is None or not meta.is_file():
        return None
    try:
        return camera_fov_deg(json.loads(meta.read_text()).get("camera"))
    except (ValueError, AttributeError):
        return None


def load_init_weights(path: Path, depth_net, pose_net, device, cfg) -> tuple[str, bool]:
    """Load ``--init``'s weights into the networks: a checkpoint, the weights.pt of a model folder
    colde-train wrote, or (the shipped model) the weights read back from its ONNX files. Returns
    what was loaded, for the model card, and whether the batch norms must stay frozen (folded)."""
    if path.is_dir():
        if not (path / "weights.pt").is_file():
            if not (path / "depth_normal.onnx").is_file():
                raise FileNotFoundError(
                    f"--init {path}: not a model folder (no weights.pt, no depth_normal.onnx) and not a checkpoint"
                )
            # only the ONNX files (the shipped model): the weights read back from them
            try:
                load_model_folder(depth_net, pose_net, path, cfg.height, cfg.width)
            except ValueError as e:
                raise ValueError(f"--init {path}: {e}") from None
            depth_net.to(device)
            pose_net.to(device)
            return f"{path} (weights read back from its ONNX files; batch norms folded, kept frozen)", True
        path = path / "weights.pt"
    if not path.is_file():
        raise FileNotFoundError(f"--init {path}: no such file")
    try:
        state = torch.load(path, map_location=device, weights_only=False)
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"--init {path}: cannot read it as a checkpoint ({e})") from None
    if not isinstance(state, dict) or not {"depth_net", "pose_net"} <= set(state):
        raise ValueError(f"--init {path}: not a colde-train checkpoint (needs depth_net and pose_net weights)")
    try:
        depth_net.load_state_dict(state["depth_net"])  # fp16 weights are cast to the networks' fp32
        pose_net.load_state_dict(state["pose_net"])
    except RuntimeError as e:
        raise ValueError(f"--init {path}: weights do not fit these networks ({str(e).splitlines()[0]})") from None
    return str(path), False


def depth_report(guards: list[CollapseGuard]) -> str:
    """The depth's spread, share at the clamp and median, and the photometric error, at the first
    and the last check (an ``--init`` run prints it at its start and its end)."""
    checked = [g for g in guards if g.start is not None]
    if not checked:
        return ""
    a, b = checked[0].start, checked[-1].last

    def line(x):
        photo = f", photometric error {x['photo']:.4f}" if "photo" in x else ""
        return f"spread {x['spread']:.3f}, {100 * x['at_clamp']:.1f}% at the clamp, median {x['median']:.2f}{photo}"

    return f"depth at the start: {line(a)}; at the end: {line(b)}"


class Trainer:
    def __init__(
        self,
        cfg: TrainConfig,
        data: list[str],
        out: str | Path,
        command: str = "",
        resume: bool = False,
        init: str | Path | None = None,
        camera: str | Path | None = None,
    ) -> None:
        self.cfg, self.out, self.command = cfg, Path(out), command
        self.init = None
        self.frozen_batch_norm = False
        self.guards: list[CollapseGuard] = []  # one per stage run, for ``depth_report``
        """True when the weights came from a model folder's ONNX files (``from_onnx``)."""
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        if self.distributed and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() and cfg.device != "cpu" else "gloo")
        self.rank = dist.get_rank() if self.distributed else 0
        self.world = dist.get_world_size() if self.distributed else 1
        self.device = resolve_device(cfg.device)
        if self.device.type == "cuda" and self.distributed:
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.manual_seed(cfg.seed)
        self.max_fov_deg = cfg.max_fov_deg if cfg.max_fov_deg is not None else init_fov_deg(init)
        self.dataset = TripletDataset(
            data,
            cfg.height,
            cfg.width,
            cfg.frame_gap,
            camera=camera,
            max_fov_deg=self.max_fov_deg,
            min_motion=cfg.min_motion,
            max_gap=cfg.max_gap,
        )  # errors before any training
        if any(s.supervised for s in cfg.stages):
            self.dataset.check_truth()
        self.data = data
        self.depth_net = DepthNormalNet(cfg.model.min_depth, cfg.model.max_depth, tuple(cfg.model.scales)).to(
            self.device
        )
        self.pose_net = PoseNet().to(self.device)
        if cfg.model.encoder_weights:
            self.depth_net.encoder.load_torchvision_weights(cfg.model.encoder_weights)
            self.pose_net.encoder.load_torchvision_weights(cfg.model.encoder_weights)
        self.stage_steps = self._stage_steps()
        self.position = Position()
        self.optimizer = None
        self.ckpt_path = self.out / "checkpoints" / "last.pt"
        self._optimizer_state = None
        if resume and self.ckpt_path.is_file():
            self._load_checkpoint()
        elif resume and init is None:
            raise FileNotFoundError(f"--resume: no checkpoint at {self.ckpt_path}")
        elif init is not None:
            self._load_init(Path(init))
        self.start_model = starting_model(
            self.depth_net, cfg.stages, init, resume and self.ckpt_path.is_file(), self._load_start
        )
        """A frozen copy of the model the run started from, for the stages that anchor the depth to it."""
        self._stop = False

    # -- schedule ------------------------------------------------------------------------------
    def _stage_steps(self) -> list[int]:
        per_epoch = math.ceil(len(self.dataset) / (self.cfg.batch_size * self.world))
        steps = [max(1, round(s.epochs * per_epoch)) for s in self.cfg.stages]
        if self.cfg.max_steps is not None:
            total_epochs = sum(s.epochs for s in self.cfg.stages)
            capped = [max(1, round(self.cfg.max_steps * s.epochs / total_epochs)) for s in self.cfg.stages]
            steps = [min(a, b) for a, b in zip(steps, capped)]
        return steps

    def _modules(self) -> dict[str, torch.nn.Module]:
        return {
            "encoder": self.depth_net.encoder,
            "depth_decoder": self.depth_net.depth_decoder,
            "normal_decoder": self.depth_net.normal_decoder,
            "pose": self.pose_net,
        }

    def enter_stage(self, k: int):
        stage = self.cfg.stages[k]
        params = []
        for name, module in self._modules().items():
            trained = name in stage.train
            module.train(trained)  # frozen modules keep their batch-norm statistics
            if self.frozen_batch_norm:  # weights read back from ONNX: the batch norms folded into them stay as loaded
                freeze_batch_norm(module)
            for p in module.parameters():
                p.requires_grad_(trained)
            if trained:
                params.extend(module.parameters())
        self.optimizer = torch.optim.Adam(params, lr=stage.lr)
        if self._optimizer_state is not None:
            self.optimizer.load_state_dict(self._optimizer_state)
            self._optimizer_state = None
        depth_net, pose_net = self.depth_net, self.pose_net
        if self.distributed:
            wrap = lambda m: DDP(m, find_unused_parameters=True) if any(p.requires_grad for p in m.parameters()) else m
            depth_net, pose_net = wrap(self.depth_net), wrap(self.pose_net)
        return stage, depth_net, pose_net

    def batches(self, stage: int, start: int, count: int):
        """Deterministic batches for steps start..count-1 of a stage; each rank its share."""
        n, bs = len(self.dataset), self.cfg.batch_size
        per_epoch = math.ceil(n / (bs * self.world))
        step = start
        while step < count:
            epoch, offset = divmod(step, per_epoch)
            g = torch.Generator().manual_seed(self.cfg.seed * 1000003 + stage * 1009 + epoch)
            perm = torch.randperm(n, generator=g).tolist()
            for b in range(offset, per_epoch):
                if step >= count:
                    return
                chunk = perm[(b * self.world + self.rank) * bs : (b * self.world + self.rank + 1) * bs]
                if len(chunk) < bs:  # wrap around so every rank steps the same number of times
                    chunk = (chunk + perm)[:bs]
                yield step, collate([self.dataset[i] for i in chunk])
                step += 1

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> bool:
        """Train every remaining stage; False when interrupted (a checkpoint was saved)."""
        self.out.mkdir(parents=True, exist_ok=True)
        previous = signal.signal(signal.SIGINT, self._on_interrupt)
        log = open(self.out / "train_log.jsonl", "a") if self.rank == 0 else None
        try:
            for k in range(self.position.stage, len(self.cfg.stages)):
                if k != self.position.stage:
                    self.position = Position(k, 0, self.position.global_step)
                    self._optimizer_state = None  # it belonged to the stage before
                # A finished stage keeps its position (k, its steps), so resuming with a larger
                # --max-steps goes on with the unfinished part of the schedule.
                if self.position.step < self.stage_steps[k] and not self._run_stage(k, log):
                    return False
                self._save_checkpoint()
        finally:
            signal.signal(signal.SIGINT, previous)
            if log:
                log.close()
        return True

    def _run_stage(self, k: int, log) -> bool:
        stage, depth_net, pose_net = self.enter_stage(k)
        count = self.stage_steps[k]
        self.dataset.truth = stage.supervised
        weights = SupervisedWeights(*stage.truth, edge=stage.edges) if stage.supervised else None
        bar = tqdm(
            total=count,
            initial=self.position.step,
            desc=f"stage {stage.name}",
            unit="step",
            disable=self.rank != 0,
            dynamic_ncols=True,
        )
        t_last = time.perf_counter()
        shown = (
            ("loss", "si_depth", "grad", "normal", "pose")
            if stage.supervised
            else ("loss", "photo", "feat", "depth", "norm", "orth", "smooth")
        )
        guard = CollapseGuard(self.cfg.guard, stage.name, self.cfg.model.min_depth, self.cfg.model.max_depth)
        self.guards.append(guard)
        for step, batch in self.batches(k, self.position.step, count):
            if guard.due(step):
                self._check_depth(guard, step, depth_net, batch.target)
            g = torch.Generator().manual_seed(self.cfg.seed + self.position.global_step)
            channel = int(torch.randint(0, 64, (1,), generator=g))  # the feature map of Eq. 3, drawn per iteration
            if stage.augment:
                images = colour_jitter(torch.cat([batch.target[:, None], batch.sources], 1), g)
                batch.target, batch.sources = images[:, 0], images[:, 1:]
            batch = batch.to(self.device)
            bf16 = self.cfg.precision == "bf16"
            if stage.supervised:
                loss, terms = supervised_loss(
                    depth_net, pose_net, batch.target, batch.sources, batch.truth, weights, bf16=bf16
                )
            else:
                anchor = (stage.anchor, start_depth(self.start_model, batch.target, bf16)) if stage.anchor else None
                lambdas = ramped_lambdas(stage, step, count)
                loss, terms = colde_loss(depth_net, pose_net, batch, self.cfg.loss, lambdas, channel, bf16, anchor)
                guard.photometric(terms["photo"])
            if not loss.requires_grad:  # e.g. stage 2 (normal decoder) with every normal term switched off
                bar.close()
                if self.rank == 0:
                    print(
                        f"stage {stage.name}: no enabled loss term depends on {', '.join(stage.train)}; "
                        "nothing to train, stage skipped"
                    )
                self.position = Position(k, count, self.position.global_step)
                return True
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.position = Position(k, step + 1, self.position.global_step + 1)
            now = time.perf_counter()
            if log and step % self.cfg.log_every == 0:
                entry = {"stage": stage.name, "step": step, "global_step": self.position.global_step}
                log.write(json.dumps({**entry, "s_per_step": now - t_last, **terms}) + "\n")
                log.flush()
            t_last = now
            bar.set_postfix({key: f"{terms[key]:.4f}" for key in shown}, refresh=False)
            bar.update(1)
            if self.position.global_step % self.cfg.checkpoint_every == 0 and not guard.strikes:
                self._save_checkpoint()  # never while the guard suspects a collapse: the last good one stays
            if self._stop:
                self._save_checkpoint()
                bar.close()
                if self.rank == 0:
                    print(f"interrupted: checkpoint saved to {self.ckpt_path}; continue with --resume")
                return False
        bar.close()
        if guard.cfg.enabled:  # the stage's last frames too: a collapse in its last steps is not exported
            self._check_depth(guard, count, depth_net, batch.target)
        return True

    def _check_depth(self, guard: CollapseGuard, step: int, depth_net, target: torch.Tensor) -> None:
        """The guard's look at the depth of ``target`` (B, 3, H, W); raises CollapseError."""
        modes = [(m, m.training) for m in depth_net.modules()]  # a frozen encoder stays in eval mode
        depth_net.eval()
        try:
            with torch.no_grad():
                depths, _, _ = depth_net(target.to(self.device), with_normals=False)
        finally:
            for module, training in modes:
                module.training = training
        guard.check(step, depths[0])

    def _on_interrupt(self, signum, frame) -> None:
        if self._stop:  # a second Ctrl-C stops at once
            raise KeyboardInterrupt
        self._stop = True

    # -- checkpoints ---------------------------------------------------------------------------
    def _save_checkpoint(self) -> None:
        if self.rank != 0:
            return
        self.ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        state = {
            "position": vars(self.position),
            "depth_net": self.depth_net.state_dict(),
            "pose_net": self.pose_net.state_dict(),
            "optimizer": self.optimizer.state_dict() if self.optimizer else None,
            "config": config_to_json(self.cfg),
            "init": self.init,
            "frozen_batch_norm": self.frozen_batch_norm,
        }
        tmp = self.ckpt_path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.ckpt_path)

    def _load_init(self, path: Path) -> None:
        """Start the schedule from another run's weights (``load_init_weights``), not from scratch."""
        self.init, frozen = load_init_weights(path, self.depth_net, self.pose_net, self.device, self.cfg)
        self.frozen_batch_norm = self.frozen_batch_norm or frozen

    def _load_start(self, path: Path, depth_net) -> None:
        load_init_weights(path, depth_net, PoseNet().to(self.device), self.device, self.cfg)

    def _load_checkpoint(self) -> None:
        state = torch.load(self.ckpt_path, map_location=self.device, weights_only=False)
        self.depth_net.load_state_dict(state["depth_net"])
        self.pose_net.load_state_dict(state["pose_net"])
        self.position = Position(**state["position"])
        self.init = state.get("init")
        self.frozen_batch_norm = bool(state.get("frozen_batch_norm", False))
        if state.get("optimizer") and self.position.step > 0:
            self._optimizer_state = state["optimizer"]

    def sample_frames(self, n: int | None = None) -> list:
        """``n`` target frames spread over the training samples, (H, W, 3) uint8 RGB as the
        network saw them (undistorted, at the training size)."""
        n = n or TYPICAL_FRAMES
        truth, self.dataset.truth = self.dataset.truth, False
        try:
            picks = np.unique(np.linspace(0, len(self.dataset) - 1, min(n, len(self.dataset))).astype(int))
            return [(self.dataset[int(i)][0][0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for i in picks]
        finally:
            self.dataset.truth = truth


def run_metadata(trainer: Trainer) -> dict:
    """What model.json records of the run: its camera, data, losses, stages, steps and command."""
    cam = trainer.dataset.sequences[0].intrinsics
    cam = Intrinsics(
        cam.width, cam.height, trainer.dataset.pinholes[0].K, cam.distortion
    )  # the pinhole the network saw
    return {
        "camera": {
            "width": cam.width,
            "height": cam.height,
            "K": cam.K.tolist(),
            "distortion": cam.distortion.to_json() if cam.distortion else None,
        },
        "training_data": [str(p) for p in trainer.data],
        "frames": len(trainer.dataset),
        "losses": {k: v for k, v in config_to_json(trainer.cfg)["loss"].items()},
        "stages": [{**s, "steps": n} for s, n in zip(config_to_json(trainer.cfg)["stages"], trainer.stage_steps)],
        "pretraining": next(
            (
                {"supervised": True, "stage": s.name, "steps": n, "unit_mm": SupervisedWeights(*s.truth).unit_mm}
                for s, n in zip(trainer.cfg.stages, trainer.stage_steps)
                if s.supervised
            ),
            {"supervised": False},
        ),
        "steps": trainer.position.global_step,
        "batch_size": trainer.cfg.batch_size,
        "train_precision": trainer.cfg.precision,  # not "precision": that key is the weights' (fp32, int8)
        "world_size": trainer.world,
        "seed": trainer.cfg.seed,
        "command": trainer.command,
        **({"init": trainer.init} if trainer.init else {}),
    }
