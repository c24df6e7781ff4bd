"""Training samples: a target frame and its neighbours t - gap, t + gap, resized, with K."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from colde_core.camera import narrowed_K
from colde_core.readers import DatasetError, open_sequence
from colde_core.train.objective import Batch
from colde_core.train.supervised import Truth
from colde_core.types import Intrinsics


class TripletDataset(Dataset):
    """Every (t - gap, t, t + gap) triplet of every sequence (any reader's input); with
    ``min_motion``, each target's gap chosen by the motion it sees (``choose_gaps``)."""

    def __init__(
        self,
        paths: list[str | Path],
        height: int,
        width: int,
        gap: int = 1,
        cache_bytes: int = 1 << 30,
        camera: str | Path | None = None,
        max_fov_deg: float | None = None,
        min_motion: float = 0.0,
        max_gap: int = 8,
    ) -> None:
        if not paths:
            raise DatasetError("no training data given")
        self.height, self.width, self.gap = height, width, gap
        # Resized frames are kept (up to cache_bytes) and read from disk once: each frame is a
        # target once and a source twice an epoch, and reading one took about 4 ms of a step.
        self.cache_bytes, self._cache, self._cached = cache_bytes, {}, 0
        self.truth = False
        """When True, each item also carries the target's depth and normals and the true T_s_t
        (a supervised stage); set by the trainer."""
        self._truth_cache: dict = {}
        self._maps: dict[int, tuple] = {}
        self.sequences = []
        self.pinholes: list[Intrinsics] = []
        """Each sequence's undistorted camera: its own K, or narrowed to ``max_fov_deg``."""
        self.views: list[torch.Tensor | None] = []
        """Each sequence's field of view at the training size (1, H, W), undistorted, or None."""
        self.paths = [str(p) for p in paths]
        self.index: list[tuple[int, int, int]] = []
        """(sequence, target frame, gap) of every sample."""
        for path in paths:
            seq = open_sequence(path, camera=camera)
            if len(seq) < 2 * gap + 1:
                raise DatasetError(f"{path}: {len(seq)} frames is too short for frame gap {gap} (needs {2 * gap + 1})")
            k = len(self.sequences)
            self.sequences.append(seq)
            cam = seq.intrinsics
            self.pinholes.append(Intrinsics(cam.width, cam.height, narrowed_K(cam, max_fov_deg)))
            self.views.append(None)
            self.index.extend((k, t, gap) for t in range(gap, len(seq) - gap))
        if not self.index:
            raise DatasetError("no training frames found in " + ", ".join(map(str, paths)))
        for k, seq in enumerate(self.sequences):
            if seq.mask is not None:
                m = self._undistort(k, seq.mask.astype(np.uint8), nearest=True)
                m = cv2.resize(m, (self.width, self.height), interpolation=cv2.INTER_NEAREST)
                self.views[k] = torch.from_numpy(m > 0).float()[None]
        if min_motion > 0:
            self.choose_gaps(min_motion, max_gap)

    def choose_gaps(self, min_motion: float, max_gap: int) -> None:
        """Each target's gap: the smallest multiple of the frame gap, up to ``max_gap``, at which
        both sources differ from it by at least ``min_motion`` (the mean absolute difference of the
        grey images at 32 x 40, each divided by its mean brightness); targets that no gap moves
        enough are left out."""
        small = {}
        for k, seq in enumerate(self.sequences):
            for i in range(len(seq)):
                grey = cv2.cvtColor(self._image(k, i), cv2.COLOR_RGB2GRAY)
                grey = cv2.resize(grey, (40, 32), interpolation=cv2.INTER_AREA).astype(np.float32)
                small[k, i] = grey / max(float(grey.mean()), 1.0)  # a flicker of the light is no motion

        def moved(k: int, a: int, b: int) -> bool:
            return float(np.abs(small[k, a] - small[k, b]).mean()) >= min_motion

        index = []
        for k, seq in enumerate(self.sequences):
            for t in range(self.gap, len(seq) - self.gap):
                for g in range(self.gap, max_gap + 1, self.gap):
                    if t - g >= 0 and t + g < len(seq) and moved(k, t, t - g) and moved(k, t, t + g):
                        index.append((k, t, g))
                        break
        if not index:
            raise DatasetError(
                f"no frame moves a mean grey difference of {min_motion} from its neighbours within {max_gap} frames: "
                "the video is still, or min_motion is set too high"
            )
        self.index = index

    def __len__(self) -> int:
        return len(self.index)

    def _undistort(self, k: int, image: np.ndarray, nearest: bool) -> np.ndarray:
        """A frame through its camera's lens distortion to the sequence's pinhole (as fusion does)."""
        cam, K = self.sequences[k].intrinsics, self.pinholes[k].K
        if cam.distortion is None and np.array_equal(K, cam.K):
            return image
        if k not in self._maps:
            size = (cam.width, cam.height)
            coeffs = np.asarray(cam.distortion.coeffs, dtype=np.float64) if cam.distortion else np.zeros(5)
            init = (
                cv2.fisheye.initUndistortRectifyMap
                if cam.distortion and cam.distortion.model == "fisheye"
                else cv2.initUndistortRectifyMap
            )
            self._maps[k] = init(cam.K, coeffs, np.eye(3), K, size, cv2.CV_32FC1)
        mx, my = self._maps[k]
        return cv2.remap(
            image,
            mx,
            my,
            cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )

    def _image(self, k: int, i: int) -> np.ndarray:
        rgb = self._cache.get((k, i))
        if rgb is not None:
            return rgb
        rgb = self._undistort(k, self.sequences[k].rgb(i), nearest=False)
        if rgb.shape[:2] != (self.height, self.width):
            rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        if self._cached + rgb.nbytes <= self.cache_bytes:
            self._cache[(k, i)] = rgb
            self._cached += rgb.nbytes
        return rgb

    def _truth(self, k: int, t: int) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        key = (k, t)
        if key in self._truth_cache:
            return self._truth_cache[key]
        frame = self.sequences[k][t]
        if frame.depth_mm is None or frame.T_world_cam is None:
            raise DatasetError(
                f"{self.paths[k]}: frame {t} has no ground-truth depth or pose; "
                "a supervised stage needs both (phantom or C3VD/SimCol3D data)"
            )
        size = (self.width, self.height)
        depth = cv2.resize(self._undistort(k, frame.depth_mm, nearest=True), size, interpolation=cv2.INTER_NEAREST)
        normals = frame.normals if frame.normals is not None else np.zeros((*frame.depth_mm.shape, 3), np.float32)
        normals = cv2.resize(self._undistort(k, normals, nearest=True), size, interpolation=cv2.INTER_NEAREST)
        value = (
            torch.from_numpy(depth)[None].float(),
            torch.from_numpy(normals).permute(2, 0, 1).float(),
            frame.T_world_cam,
        )
        if len(self._truth_cache) < 6000:  # about 2 GB at 128 x 160
            self._truth_cache[key] = value
        return value

    def check_truth(self) -> None:
        """Raise DatasetError unless every sequence has ground-truth depth and poses (read its first frame)."""
        for k, seq in enumerate(self.sequences):
            self._truth(k, self.gap)

    def __getitem__(self, item: int):
        k, t, gap = self.index[item]
        frames = [self._image(k, i) for i in (t, t - gap, t + gap)]
        images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0
        K = torch.from_numpy(self.pinholes[k].scaled(self.width, self.height).K).float()
        view = self.views[k]
        if not self.truth:
            return images, K, None, view
        depth, normals, T_wt = self._truth(k, t)
        T_s_t = [np.linalg.inv(self._truth(k, i)[2]) @ T_wt for i in (t - gap, t + gap)]
        return images, K, (depth, normals, torch.from_numpy(np.stack(T_s_t)).float()), view


def collate(items) -> Batch:
    images = torch.stack([i[0] for i in items])
    K = torch.stack([i[1] for i in items])
    truth = None
    if items[0][2] is not None:
        truth = Truth(*(torch.stack([i[2][j] for i in items]) for j in range(3)))
    view = None
    if any(i[3] is not None for i in items):  # a sequence without a mask sees its whole frame
        view = torch.stack([i[3] if i[3] is not None else torch.ones(1, *images.shape[-2:]) for i in items])
    return Batch(images[:, 0], images[:, 1:], K, torch.linalg.inv(K), truth, view)
