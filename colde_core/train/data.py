"""Training samples: a target frame and its neighbours t - gap, t + gap, resized, with K."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from colde_core.readers import DatasetError, open_sequence
from colde_core.train.objective import Batch


class TripletDataset(Dataset):
    """Every (t - gap, t, t + gap) triplet of every sequence (any reader's input)."""

    def __init__(self, paths: list[str | Path], height: int, width: int, gap: int = 1, cache_bytes: int = 1 << 30) -> None:
        if not paths:
            raise DatasetError("no training data given")
        self.height, self.width, self.gap = height, width, gap
        # Resized frames are kept (up to cache_bytes) and read from disk once: each frame is a
        # target once and a source twice an epoch, and reading one took about 4 ms of a step.
        self.cache_bytes, self._cache, self._cached = cache_bytes, {}, 0
        self.sequences = []
        self.index: list[tuple[int, int]] = []
        for path in paths:
            seq = open_sequence(path)
            if len(seq) < 2 * gap + 1:
                raise DatasetError(f"{path}: {len(seq)} frames is too short for frame gap {gap} (needs {2 * gap + 1})")
            k = len(self.sequences)
            self.sequences.append(seq)
            self.index.extend((k, t) for t in range(gap, len(seq) - gap))
        if not self.index:
            raise DatasetError("no training frames found in " + ", ".join(map(str, paths)))

    def __len__(self) -> int:
        return len(self.index)

    def _image(self, k: int, i: int) -> np.ndarray:
        rgb = self._cache.get((k, i))
        if rgb is not None:
            return rgb
        rgb = self.sequences[k].rgb(i)
        if rgb.shape[:2] != (self.height, self.width):
            rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        if self._cached + rgb.nbytes <= self.cache_bytes:
            self._cache[(k, i)] = rgb
            self._cached += rgb.nbytes
        return rgb

    def __getitem__(self, item: int):
        k, t = self.index[item]
        seq = self.sequences[k]
        frames = [self._image(k, i) for i in (t, t - self.gap, t + self.gap)]
        images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0
        K = torch.from_numpy(seq.intrinsics.scaled(self.width, self.height).K).float()
        return images, K


def collate(items) -> Batch:
    images = torch.stack([i for i, _ in items])
    K = torch.stack([k for _, k in items])
    return Batch(images[:, 0], images[:, 1:], K, torch.linalg.inv(K))
