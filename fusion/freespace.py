"""What the camera's rays crossed: a coarse grid of free, occupied and unknown space.

Every fused frame's depth (every ``ray_stride``-th pixel) is carved into the grid: the cells a
ray crosses before it meets the wall are free, the cell where it meets the wall is occupied;
the reconstructed wall (the mesher's wall samples) is occupied too. Cells no ray reached are
unknown. Unsurveyed wall is where unknown space touches free space (a frontier, as exploration
planners find it in voxblox- or nvblox-style maps): behind a seen wall the occupied shell keeps
the two apart, but where wall was never seen (a pocket behind an overhanging fold, a patch off to
one side, a diverticulum) the free lumen runs straight into unknown space. Nothing here unrolls
the wall, so a pocket behind a fold is found even where the fold's front face was seen.

The grid is dense over the box the carved cells span, grown as the camera moves on.
"""

from __future__ import annotations

import numpy as np

FREE, OCCUPIED = np.uint8(1), np.uint8(2)
MARGIN = 12
"""Unknown cells kept around everything carved. More than a shadow's reach (``steps`` + 2), so
growing the grid changes no answer outside the cells a carving changed."""
GROW = 64  # cells added beyond the carved box when the grid grows (a copy of the grid each time)


class FreeSpace:
    def __init__(self, cell: float, max_range: float, max_cells: int = 2**27, fill: int = 4) -> None:
        """``cell``: edge of a grid cell (map units); ``max_range``: rays are carved no further
        (the fusion's own depth limit); ``max_cells``: the grid's size limit (bytes, one a cell);
        ``fill``: carve the beams between neighbouring rays too (``carve``), a 1/``fill`` share of
        their sub-rays in each view, in turn (1: all of them in every view; 0: the rays alone), so
        that no cell of the lumen is left unknown for lying between two rays."""
        self.cell, self.max_range, self.max_cells = float(cell), float(max_range), int(max_cells)
        self.fill = int(fill)
        self.lo = np.zeros(3, np.int64)
        self.grid = np.zeros((0, 0, 0), np.uint8)
        self.views = 0
        # what changed since the last read (cell box), and the last read's shadow: a read redoes
        # only the changed box (grown by the shadow's reach), so its cost follows the new wall,
        # not the whole map
        self._dirty: tuple[np.ndarray, np.ndarray] | None = None
        self._shadow = np.zeros((0, 3), np.int64)
        self._shadow_steps = -1
        # cells where a ray met wall seen too obliquely to fuse: looked at, neither free nor held
        self._looked = np.zeros((0, 3), np.int64)
        self._looked_new: list[np.ndarray] = []

    # -- filling ------------------------------------------------------------------------------
    def carve(self, T_world_cam: np.ndarray, depth: np.ndarray, K: np.ndarray) -> None:
        """One view: ``depth`` (h, w) along z, 0 where unknown (no ray), with its camera ``K``.
        A negative depth is wall the camera looked at but did not fuse (seen too obliquely): it
        carves nothing and is kept as looked at (``looked``).

        Each pixel's ray is free up to a cell short of its depth. Neighbouring rays part with
        depth: past ``cell * f`` they are more than a cell apart, and the cells between them would
        stay unknown beside free ones, a frontier in open lumen that reads as unseen wall (the
        decimated rays of a colon 13 mm across left 0.35 cm^2 of it on one hard-tune colon). So,
        with ``fill``, each square of four valid rays also carves sub-rays between them, as many as
        keep them within a cell of each other, up to the nearest of the four depths (so a fold's
        edge never carves the pocket behind it). They cost several times the rays, and the next
        views look at nearly the same lumen: so each view carves every ``fill``-th of them, the
        next view the next share."""
        h, w = depth.shape
        v, u = np.mgrid[0:h, 0:w]
        d = depth.astype(np.float32).ravel()
        self._look(T_world_cam, u.ravel(), v.ravel(), d, K)
        ray = d > 0
        if not ray.any():
            return
        x = ((u.ravel()[ray] - K[0, 2]) / K[0, 0]).astype(np.float32)
        y = ((v.ravel()[ray] - K[1, 2]) / K[1, 1]).astype(np.float32)
        d = d[ray]
        end = np.minimum(d, self.max_range) - self.cell  # free up to a cell short of the wall
        z = self._steps(0.0, self.max_range)
        r, k = np.nonzero(z[None, :] < end[:, None])
        zk = z[k]
        free_cam = np.stack([x[r] * zk, y[r] * zk, zk], axis=1)
        if self.fill > 0 and h > 1 and w > 1:
            free_cam = np.concatenate([free_cam, self._beams(depth.astype(np.float32), K)])
        hit = d <= self.max_range
        occ_cam = np.stack([x[hit] * d[hit], y[hit] * d[hit], d[hit]], axis=1)
        R, t = T_world_cam[:3, :3].astype(np.float32), T_world_cam[:3, 3].astype(np.float32)
        # every sample lies between the camera and its rays' far ends (a sub-ray, between four rays
        # and no deeper than the nearest): their cells bound the view's
        far = np.minimum(d, self.max_range)
        bound = self._index(np.concatenate([np.stack([x * far, y * far, far], axis=1) @ R.T + t, t[None]]))
        lo, hi = bound.min(axis=0), bound.max(axis=0)
        held = self._fit(lo, hi)
        self._set_points(free_cam @ R.T + t, FREE, held)
        self._set_points(occ_cam @ R.T + t, OCCUPIED, held)
        self._dirty = (
            (lo, hi) if self._dirty is None else (np.minimum(self._dirty[0], lo), np.maximum(self._dirty[1], hi))
        )
        self.views += 1

    def _steps(self, z0: float, z1: float) -> np.ndarray:
        """The depths a ray is sampled at in [z0, z1): every half cell, on one grid for all rays."""
        step = 0.5 * self.cell
        k = np.arange(int(np.floor(z0 / step)), int(np.ceil(z1 / step)))
        z = ((k + 0.5) * step).astype(np.float32)
        return z[(z >= z0) & (z < z1)]

    def _beams(self, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
        """Camera-frame samples (n, 3) of the sub-rays between each square of four valid rays
        (``carve``): of the m x m of them where the rays are between m - 1 and m cells apart, this
        view's share."""
        near = np.minimum(np.minimum(depth[:-1, :-1], depth[1:, :-1]), np.minimum(depth[:-1, 1:], depth[1:, 1:]))
        vq, uq = np.nonzero(near > 0)  # all four rays valid (0: none, negative: not fused)
        if not len(vq):
            return np.zeros((0, 3), np.float32)
        end = np.minimum(near[vq, uq], self.max_range) - self.cell
        apart = self.cell * min(K[0, 0], K[1, 1])  # the depth at which neighbouring rays are a cell apart
        parts = []
        for m in range(2, int(np.ceil(end.max() / apart)) + 1):
            z = self._steps((m - 1) * apart, m * apart)
            r, k = np.nonzero(z[None, :] < end[:, None])
            if not len(r):
                continue
            o = (np.arange(m, dtype=np.float32) + 0.5) / m
            ou, ov = (a.ravel() for a in np.meshgrid(o, o))
            turn = np.arange(m * m) % self.fill == self.views % self.fill  # this view's share
            ou, ov = ou[turn], ov[turn]
            if not len(ou):
                continue
            xs = (uq[r, None] + ou[None, :] - K[0, 2]) / K[0, 0]
            ys = (vq[r, None] + ov[None, :] - K[1, 2]) / K[1, 1]
            zk = np.broadcast_to(z[k][:, None], xs.shape)
            parts.append(np.stack([xs * zk, ys * zk, zk], axis=-1).reshape(-1, 3).astype(np.float32))
        return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)

    def mark_occupied(self, points: np.ndarray) -> None:
        """Wall points (n, 3) seen by the map: their cells hold wall."""
        if len(points) and self.grid.size:
            idx = self._index(np.asarray(points, np.float32))
            i = idx - self.lo
            inside = ((i >= 0) & (i < np.array(self.grid.shape))).all(axis=1)
            new = inside.copy()
            new[inside] = (self.grid[i[inside, 0], i[inside, 1], i[inside, 2]] & OCCUPIED) == 0
            if new.any():
                self._set(idx[new], OCCUPIED)
                self._touch(idx[new])

    def _look(self, T_world_cam: np.ndarray, u: np.ndarray, v: np.ndarray, d: np.ndarray, K: np.ndarray) -> None:
        seen = d < 0
        if not seen.any():
            return
        z = np.minimum(-d[seen], self.max_range)
        cam = np.stack([(u[seen] - K[0, 2]) / K[0, 0] * z, (v[seen] - K[1, 2]) / K[1, 1] * z, z], axis=1).astype(
            np.float32
        )
        R, t = T_world_cam[:3, :3].astype(np.float32), T_world_cam[:3, 3].astype(np.float32)
        self._looked_new.append(np.unique(self._index(cam @ R.T + t), axis=0))

    # -- reading -------------------------------------------------------------------------------
    def looked(self) -> np.ndarray:
        """Centres (n, 3) of the cells where a ray met wall seen too obliquely to fuse (each once):
        wall the camera looked at that the map does not hold."""
        if self._looked_new:
            self._looked = np.unique(np.concatenate([self._looked, *self._looked_new]), axis=0)
            self._looked_new = []
        return ((self._looked + 0.5) * self.cell).astype(np.float32)

    def frontier(self) -> np.ndarray:
        """Centres (n, 3) of the unknown cells that touch a free cell (6-neighbours) and lie at
        least a cell from any occupied one (26-neighbours): the openings into unseen space."""
        g = self.grid
        if g.size == 0:
            return np.zeros((0, 3), np.float32)
        free = g == FREE
        near_free = _shifted_any(free, diagonal=False)
        near_occ = _shifted_any((g & OCCUPIED) > 0, diagonal=True)
        front = (g == 0) & near_free & ~near_occ
        idx = np.argwhere(front)
        return ((idx + self.lo + 0.5) * self.cell).astype(np.float32)

    def shadow(self, steps: int) -> np.ndarray:
        """Centres (n, 3) of the unknown space within ``steps`` cells (6-connected, through
        unknown cells only) of the frontier: the unseen pockets the frontier opens into, as far
        as a fold is deep. Behind a seen wall the occupied shell stops it.

        Only what changed since the last call is computed again: a cell's answer depends on cells
        at most ``steps`` + 2 away, so the answers within that of a changed cell are redone, from a
        box twice that wide around the changed cells; the rest is the last call's answer."""
        if self.grid.size == 0:
            return np.zeros((0, 3), np.float32)
        shape = np.array(self.grid.shape)
        if steps != self._shadow_steps or steps + 3 > MARGIN:  # the first read, or growth could change answers
            box0, box1, previous = np.zeros(3, np.int64), shape.copy(), np.zeros((0, 3), np.int64)
        elif self._dirty is None:
            return ((self._shadow + 0.5) * self.cell).astype(np.float32)
        else:
            pad = 2 * (steps + 2) + 1
            box0 = np.maximum(self._dirty[0] - self.lo - pad, 0)
            box1 = np.minimum(self._dirty[1] - self.lo + pad + 1, shape)
            previous = self._shadow
        g = self.grid[box0[0] : box1[0], box0[1] : box1[1], box0[2] : box1[2]]
        region = _shadow_in(g, steps)
        trust0 = box0 + np.where(box0 > 0, steps + 2, 0)  # a face inside the grid has unseen neighbours
        trust1 = box1 - np.where(box1 < shape, steps + 2, 0)
        inner = np.zeros(g.shape, bool)
        a, b = trust0 - box0, trust1 - box0
        inner[a[0] : b[0], a[1] : b[1], a[2] : b[2]] = True
        rel = previous - self.lo
        redone = ((rel >= trust0) & (rel < trust1)).all(axis=1)
        found = np.argwhere(region & inner) + box0 + self.lo
        self._shadow = np.concatenate([previous[~redone], found])
        self._shadow_steps, self._dirty = steps, None
        return ((self._shadow + 0.5) * self.cell).astype(np.float32)

    def free_faces(self, points: np.ndarray) -> np.ndarray:
        """For each point's cell, how many of its 6 face neighbours are free: the frontier's surface
        there, in cell faces (0 for a cell inside unseen space)."""
        if len(points) == 0 or self.grid.size == 0:
            return np.zeros(len(points), np.int64)
        i = self._index(np.asarray(points, np.float32)) - self.lo
        shape = np.array(self.grid.shape)
        count = np.zeros(len(i), np.int64)
        for axis in range(3):
            for step in (-1, 1):
                j = i.copy()
                j[:, axis] += step
                inside = ((j >= 0) & (j < shape)).all(axis=1)
                count[inside] += self.grid[j[inside, 0], j[inside, 1], j[inside, 2]] == FREE
        return count

    @property
    def nbytes(self) -> int:
        return int(self.grid.nbytes)

    # -- the grid ------------------------------------------------------------------------------
    def _index(self, points: np.ndarray) -> np.ndarray:
        return np.floor(points / self.cell).astype(np.int64)

    def _touch(self, idx: np.ndarray) -> None:
        lo, hi = idx.min(axis=0), idx.max(axis=0)
        self._dirty = (
            (lo, hi) if self._dirty is None else (np.minimum(self._dirty[0], lo), np.maximum(self._dirty[1], hi))
        )

    def _fit(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Grow the grid to hold cells lo..hi (inclusive), keeping what it holds, by ``GROW``
        cells more where it grows (one copy now and then, not one a frame); beyond ``max_cells``
        it stops growing (cells outside are dropped by ``_set``). Whether it holds them now."""
        want_lo, want_hi = lo, hi
        lo, hi = lo - MARGIN, hi + MARGIN
        if self.grid.size:
            old_hi = self.lo + np.array(self.grid.shape) - 1
            if (lo >= self.lo).all() and (hi <= old_hi).all():
                return True
            lo = np.where(lo < self.lo, lo - GROW, self.lo)
            hi = np.where(hi > old_hi, hi + GROW, old_hi)
        shape = hi - lo + 1
        if int(np.prod(shape)) <= self.max_cells:
            grid = np.zeros(tuple(int(s) for s in shape), np.uint8)
            if self.grid.size:
                o = self.lo - lo
                grid[
                    o[0] : o[0] + self.grid.shape[0], o[1] : o[1] + self.grid.shape[1], o[2] : o[2] + self.grid.shape[2]
                ] = self.grid
            self.grid, self.lo = grid, lo
        return (
            bool(self.grid.size)
            and (want_lo >= self.lo).all()
            and (want_hi < self.lo + np.array(self.grid.shape)).all()
        )

    def _set_points(self, points: np.ndarray, bit: np.uint8, held: bool) -> None:
        """``_set`` for the cells of world points (n, 3), by flat index (a view's hundreds of
        thousands of samples: the per-point bounds test and 3-D indexing were most of a carving);
        ``held``: the grid is known to hold them all (``_fit``)."""
        i = np.floor(points / np.float32(self.cell)).astype(np.int32) - self.lo.astype(np.int32)
        shape = self.grid.shape
        if not held:  # the grid is at its size limit
            i = i[((i >= 0) & (i < np.array(shape))).all(axis=1)]
        flat = (i[:, 0] * shape[1] + i[:, 1]) * shape[2] + i[:, 2]  # int32: the grid is under 2^31 cells
        self.grid.reshape(-1)[flat] |= bit

    def _set(self, idx: np.ndarray, bit: np.uint8) -> None:
        i = idx - self.lo
        inside = ((i >= 0) & (i < np.array(self.grid.shape))).all(axis=1)
        i = i[inside]
        self.grid[i[:, 0], i[:, 1], i[:, 2]] |= bit


def _shadow_in(g: np.ndarray, steps: int) -> np.ndarray:
    """The shadow (see ``FreeSpace.shadow``) of a block of the grid, as a bool array."""
    unknown = g == 0
    region = unknown & _shifted_any(g == FREE, diagonal=False) & ~_shifted_any((g & OCCUPIED) > 0, diagonal=True)
    for _ in range(steps):
        grown = region.copy()
        _or_shift_all(grown, region)
        grown &= unknown
        if grown.sum() == region.sum():
            break
        region = grown
    return region


def _shifted_any(mask: np.ndarray, diagonal: bool) -> np.ndarray:
    """Cells with a True neighbour: the 6 face neighbours, or all 26 (and itself) when ``diagonal``."""
    out = mask.copy() if diagonal else np.zeros_like(mask)
    if diagonal:  # separable: dilate along each axis in turn (a 3x3x3 cube)
        for axis in range(3):
            grown = out.copy()
            _or_shift(grown, out, axis)
            out = grown
        return out
    for axis in range(3):
        _or_shift(out, mask, axis)
    return out


def _or_shift(target: np.ndarray, source: np.ndarray, axis: int) -> None:
    """target |= source shifted by +1 and by -1 along ``axis``."""
    n = source.shape[axis]
    if n < 2:
        return
    a = [slice(None)] * 3
    b = [slice(None)] * 3
    a[axis], b[axis] = slice(1, None), slice(None, n - 1)
    target[tuple(a)] |= source[tuple(b)]
    target[tuple(b)] |= source[tuple(a)]


def _or_shift_all(target: np.ndarray, source: np.ndarray) -> None:
    for axis in range(3):
        _or_shift(target, source, axis)
