"""Unsurveyed wall as holes, found in 3D and drawn on the unrolled colon.

The camera path, each place counted once (``travelled``) and smoothed, is the centreline
(``Centreline``). Every point of the wall maps to (s, theta): s the distance along the path from
the session's first frame, theta the angle around the lumen from a reference that starts as the
first camera's "up" and is carried along without twisting (a rotation-minimising frame).

Holes (``holes.method`` ``frontier``, the default): the free-space grid of ``fusion.freespace``
gives the unknown space that opens into the lumen the rays crossed, followed a fold's depth toward
the wall (``FreeSpace.shadow``). Its 26-connected clusters inside the travelled segment (both
open ends of the tube excluded) are the holes, sized by their footprint on the unrolled wall. So a
pocket behind an overhanging fold is found even where the fold's front face was seen.
``unrolled`` (the first version, after ColonHoleDetect) finds holes on the (s, theta) grid
alone: cells no wall sample maps to. That grid is the report's picture either way.

An update redoes only what changed near the camera (``UnrollCache``, ``KeptClusters``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from fusion.config import HoleConfig

OUT_OF_RANGE, SEEN, UNSEEN = 0, 1, 2


def coverage_text(coverage: dict, digits: int = 0) -> str:
    """A report's coverage for a person: ``73%``, or why there is no figure yet."""
    if coverage.get("judged", True) is False:
        return "not judged yet (too little of the path lies between its two open ends)"
    return f"{100 * coverage.get('fraction', 0.0):.{digits}f}%"


@dataclass
class Hole:
    id: int
    center: list[float]
    """World point on the wall at the hole's middle (mesh units)."""
    area: float
    """Mesh units^2."""
    area_fraction: float
    """Of the reconstructed wall's area."""
    clock: int
    """1..12 around the lumen as seen from the camera when it was there; 12 = camera up."""
    distance: float
    """Along the travelled path from the session's first frame (mesh units)."""
    length: float
    """Extent along the path."""
    arc_deg: float
    """Extent around the lumen, degrees."""
    frame: int
    """The frame whose camera was nearest the hole (to go back to)."""
    first_seen_frame: int
    """The frame at which the hole was first reported."""
    points: list[list[float]] = field(default_factory=list)
    """Up to 64 world points on the hole (for drawing and scoring)."""
    rim: list[list[float]] = field(default_factory=list)
    """Up to 48 world points on the wall around the hole, ``RIM_CELLS`` out (the outline a picture draws)."""
    area_cm2: float | None = None
    """``area`` in cm^2, by the report's ``units`` (its source named there)."""
    distance_cm: float | None = None
    length_cm: float | None = None

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class HoleReport:
    holes: list[Hole]
    coverage: dict
    frame: int
    """Latest frame the report includes (-1 before any)."""
    grid: np.ndarray | None = None
    """(rows = s cells, cols = angle cells) uint8: OUT_OF_RANGE, SEEN, UNSEEN."""
    units: dict = field(default_factory=dict)
    """How map units become mm: ``mm_per_unit`` and its ``source`` (ground truth, a calibration,
    or the lumen prior), with ``lumen_diameter`` measured on the map (map units)."""

    def to_json(self) -> dict:
        return {
            "holes": [h.to_json() for h in self.holes],
            "coverage": self.coverage,
            "frame": self.frame,
            "units": self.units,
        }

    @classmethod
    def from_json(cls, value: dict) -> HoleReport:
        """A report as sent on the wire (no grid)."""
        names = set(Hole.__dataclass_fields__)
        holes = [Hole(**{k: v for k, v in h.items() if k in names}) for h in value.get("holes", [])]
        return cls(holes, value.get("coverage", {}), int(value.get("frame", -1)), units=value.get("units", {}))

    @classmethod
    def empty(cls) -> HoleReport:
        """No travelled segment yet: the path is shorter than the two open ends' margins, so no
        wall is judged and ``fraction`` (0) means nothing (``judged`` false)."""
        return cls(
            [],
            {
                "fraction": 0.0,
                "judged": False,
                "judged_length": 0.0,
                "holes": 0,
                "hole_area": 0.0,
                "wall_area": 0.0,
                "path_length": 0.0,
            },
            -1,
        )


def travelled(positions: np.ndarray, back: int = 5, resume: tuple[int, list[int]] | None = None) -> np.ndarray:
    """Indices of the poses that reach new ground, in order along the colon.

    A withdrawal that goes back over wall it has passed (and on again) would lay the camera path
    over itself, and a path-distance ``s`` would then count the same wall twice and judge wall
    beyond the turn as travelled. A pose is kept when the kept path's nearest point to it is one of
    its ends and it lies beyond that end (past the point ``back`` poses before it): the path's
    extent along the colon, each place once.

    ``resume``: (n, the kept list of ``positions[:n]``) from an earlier call on the same first n
    poses: only the poses after them are walked (``kept`` is extended in place)."""
    positions = np.asarray(positions, np.float64)
    if len(positions) < 3:
        return np.arange(len(positions))
    start, kept = (1, [0]) if resume is None or resume[0] < 3 else resume
    for i in range(start, len(positions)):
        p = positions[i]
        pts = positions[kept]
        j = int(np.argmin(np.linalg.norm(pts - p, axis=1)))
        if len(kept) == 1:
            kept.append(i)
        elif j == len(kept) - 1 and np.dot(p - pts[-1], pts[-1] - pts[max(0, len(kept) - 1 - back)]) > 0:
            kept.append(i)
        elif j == 0 and np.dot(p - pts[0], pts[0] - pts[min(len(kept) - 1, back)]) > 0:
            kept.insert(0, i)
    return np.array(kept, np.int64)


class Centreline:
    """The smoothed camera path, resampled every ``step``, with a twist-free frame (t, u, v)."""

    def __init__(self, positions: np.ndarray, ups: np.ndarray, step: float, smooth: float) -> None:
        positions = np.asarray(positions, np.float64)
        seg = np.linalg.norm(np.diff(positions, axis=0), axis=1)
        along = np.concatenate([[0.0], np.cumsum(seg)])
        self.frame_s = along
        """Path distance of every input pose (unsmoothed)."""
        self.poses = np.arange(len(positions))
        """Which of the caller's poses each input was (``HoleFinder.grid_for`` passes a subset)."""
        self.length = float(along[-1])
        self.step = step
        # samples at whole steps (the last at the path's end): a longer path keeps the samples it
        # had, so an update can keep what it unrolled against them (``UnrollCache``)
        n = max(2, int(np.ceil(self.length / step)) + 1)
        self.s = np.minimum(np.arange(n) * step, self.length)
        pts = (
            np.stack([np.interp(self.s, along, positions[:, k]) for k in range(3)], axis=1)
            if self.length > 0
            else np.repeat(positions[:1], n, 0)
        )
        w = max(1, int(round(smooth / step)))
        if w > 1 and n > 2:
            kernel = np.ones(2 * w + 1) / (2 * w + 1)
            padded = np.pad(pts, ((w, w), (0, 0)), mode="edge")
            pts = np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(3)], axis=1)
        self.points = pts
        t = np.gradient(pts, axis=0)
        norms = np.linalg.norm(t, axis=1, keepdims=True)
        t = np.where(norms > 1e-12, t / np.maximum(norms, 1e-12), [0.0, 0.0, 1.0])
        self.t = t
        u = np.empty_like(t)
        up = np.asarray(ups[0], np.float64)
        for k in range(n):
            up = up - np.dot(up, t[k]) * t[k]
            nu = np.linalg.norm(up)
            if nu < 1e-9:  # up along the path: any perpendicular will do
                up = np.cross(t[k], [1.0, 0.0, 0.0] if abs(t[k][0]) < 0.9 else [0.0, 1.0, 0.0])
                nu = np.linalg.norm(up)
            up = up / nu
            u[k] = up
        self.u, self.v = u, np.cross(t, u)
        self._nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(self.points.astype(np.float32)))
        self._nns.knn_index()

    def unroll(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World points (N, 3) -> s, theta (radians, [0, 2 pi)), radius, nearest sample index."""
        if len(points) == 0:
            return np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
        idx, _ = self._nns.knn_search(o3c.Tensor(np.ascontiguousarray(points, np.float32)), 1)
        k = idx.numpy()[:, 0].astype(np.int64)
        d = points - self.points[k]
        along = np.einsum("ij,ij->i", d, self.t[k])
        x, y = np.einsum("ij,ij->i", d, self.u[k]), np.einsum("ij,ij->i", d, self.v[k])
        s = self.s[k] + along
        theta = np.mod(np.arctan2(y, x), 2 * np.pi)
        return s, theta, np.hypot(x, y), k

    def unroll_with_distance(self, points: np.ndarray) -> tuple[np.ndarray, ...]:
        """``unroll`` and each point's distance to its nearest sample."""
        s, theta, r, k = self.unroll(points)
        return s, theta, r, k, np.hypot(s - self.s[k], r)

    def wall_points(self, rows: np.ndarray, theta: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """``wall_point`` for many points at once, each at its row's sample (n, 3)."""
        rows = np.asarray(rows, np.int64)
        th = np.asarray(theta, np.float64)[:, None]
        return self.points[rows] + np.asarray(radius, np.float64)[:, None] * (
            np.cos(th) * self.u[rows] + np.sin(th) * self.v[rows]
        )

    def wall_point(self, s: float, theta: float, radius: float) -> np.ndarray:
        k = int(np.argmin(np.abs(self.s - s)))
        return self.points[k] + radius * (np.cos(theta) * self.u[k] + np.sin(theta) * self.v[k])


class UnrollCache:
    """``Centreline.unroll`` kept across updates, for points named by int64 keys.

    Between two updates the centreline grows at its end and its samples before the last
    smoothing window stay as they were (``stable``: compared exactly). A kept point's nearest
    sample is still its nearest while that sample is stable and no changed or new sample can be
    nearer: all of those lie in a ball (centre c, radius R), and a point farther than its distance
    d from that ball keeps its answer. Only the wall near the camera's recent path is unrolled
    again: at frame 5000 of a long run the nearest-sample search over every wall sample and
    unseen cell took 0.13 s of the hole search's 0.54 s."""

    def __init__(self) -> None:
        self._line: Centreline | None = None
        self._kept: dict[str, tuple[np.ndarray, ...]] = {}
        self.stable = 0
        self._ball: tuple[np.ndarray, float] | None = None
        self.reused = 0
        """Points of the last ``unroll`` answered from what was kept."""

    def rebase(self, line: Centreline) -> None:
        """Start an update on ``line``: how many of its samples are those of the last one."""
        old, n = self._line, 0
        if old is not None:
            m = min(len(old.s), len(line.s))
            same = (
                (old.points[:m] == line.points[:m]).all(axis=1)
                & (old.t[:m] == line.t[:m]).all(axis=1)
                & (old.u[:m] == line.u[:m]).all(axis=1)
            )
            n = int(np.argmin(same)) if not same.all() else m
        self._line, self.stable = line, n
        changed = line.points[n:]
        if len(changed):
            c = changed.mean(axis=0)
            self._ball = (c, float(np.linalg.norm(changed - c, axis=1).max()))
        else:
            self._ball = None
        if n == 0:
            self._kept.clear()

    def unroll(
        self, name: str, keys: np.ndarray, points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``Centreline.unroll`` of ``points`` on the rebased line (keys: unique per point)."""
        line = self._line
        n = len(points)
        out = [np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, np.int64), np.zeros(n)]
        redo = np.ones(n, bool)
        kept = self._kept.get(name)
        if kept is not None and n and len(kept[0]):
            keys_old = kept[0]
            at = np.minimum(np.searchsorted(keys_old, keys), len(keys_old) - 1)
            hit = (keys_old[at] == keys) & (kept[4][at] < self.stable)
            if self._ball is not None:
                c, radius = self._ball
                hit &= np.linalg.norm(points - c, axis=1) - radius > kept[5][at]
            for a, b in zip(out, kept[1:]):
                a[hit] = b[at[hit]]
            redo = ~hit
        self.reused = int(n - redo.sum())
        if redo.any():
            for a, b in zip(out, line.unroll_with_distance(points[redo])):
                a[redo] = b
        order = np.argsort(keys, kind="stable")
        self._kept[name] = (keys[order], *(a[order] for a in out))
        return out[0], out[1], out[2], out[3]


class KeptClusters:
    """Clusters of grid cells (linked within ``link`` cells, as DBSCAN with one point per core)
    kept across updates: only the clusters that lost a cell or touch a new one are clustered again.

    A cluster that lost no cell and touches no new cell is still a cluster; the ones that did, with
    the new cells, are whole clusters of the new set, so clustering them alone is exact. The labels
    are numbered as DBSCAN numbers them (by each cluster's first point in the input), so the
    answer is DBSCAN's on the whole set. At frame 5000 of a long run, clustering every unseen cell
    took 0.08-0.10 s of the hole search's 0.54 s."""

    def __init__(self, link: float, cell: float) -> None:
        self.link, self.cell = link, cell
        reach = int(np.floor(link))
        grid = np.stack(np.meshgrid(*[np.arange(-reach, reach + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
        grid = grid[(np.linalg.norm(grid, axis=1) <= link) & (np.abs(grid).sum(axis=1) > 0)]
        self._offsets = (grid[:, 0].astype(np.int64) << 42) + (grid[:, 1].astype(np.int64) << 21) + grid[:, 2]
        self._keys = np.zeros(0, np.int64)  # sorted
        self._labels = np.zeros(0, np.int64)
        self.reclustered = 0
        """Cells clustered again by the last ``labels`` (the rest kept their cluster)."""

    def labels(self, keys: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Cluster label (0, 1, ...) of each point; ``keys``: ``cell_keys`` of the points' cells."""
        n = len(keys)
        if n == 0:
            self._keys, self._labels, self.reclustered = keys.copy(), np.zeros(0, np.int64), 0
            return np.zeros(0, np.int64)
        order = np.argsort(keys, kind="stable")
        ks = keys[order]
        labels = np.full(n, -1, np.int64)
        redo = np.ones(n, bool)
        if len(self._keys):
            at = np.minimum(np.searchsorted(self._keys, ks), len(self._keys) - 1)
            known = self._keys[at] == ks
            stay = np.minimum(np.searchsorted(ks, self._keys), n - 1)
            lost = ks[stay] != self._keys
            touched = [self._labels[lost]]
            new = ks[~known]
            for off in self._offsets:  # the old clusters a new cell touches
                nb = new + off
                j = np.minimum(np.searchsorted(self._keys, nb), len(self._keys) - 1)
                touched.append(self._labels[j[self._keys[j] == nb]])
            touched = np.unique(np.concatenate(touched))
            kept = known & ~np.isin(self._labels[at], touched)
            labels[kept] = self._labels[at[kept]]
            redo = ~kept
        self.reclustered = int(redo.sum())
        if redo.any():
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[order][redo].astype(np.float64)))
            sub = np.asarray(cloud.cluster_dbscan(eps=self.link * self.cell, min_points=1), np.int64)
            labels[redo] = sub + (labels.max() + 1)
        # numbered by each cluster's first point in the caller's order, as DBSCAN numbers them
        mine = np.empty(n, np.int64)
        mine[order] = labels
        _, first, inverse = np.unique(mine, return_index=True, return_inverse=True)
        rank = np.empty(len(first), np.int64)
        rank[np.argsort(first)] = np.arange(len(first))
        result = rank[inverse.reshape(-1)]
        self._keys, self._labels = ks, result[order]
        return result


def cell_keys(cells: np.ndarray) -> np.ndarray:
    """One int64 per (n, 3) integer cell (|coordinate| < 2^20)."""
    k = cells.astype(np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


@dataclass
class UnrolledGrid:
    """The (s, theta) cell grid of one centreline."""

    line: Centreline
    cell: float
    bins: int
    margin: float

    @property
    def rows(self) -> int:
        return len(self.line.s)

    def cells(self, points: np.ndarray, unrolled=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row, column of each point (and a mask of points inside the path's s range).

        A row is one centreline sample's slice of the wall (its nearest points): binning by the
        continuous s instead would compress the inner side of a bend and leave rows that no
        wall maps to."""
        s, theta, _, rows = unrolled if unrolled is not None else self.line.unroll(points)
        half = 0.5 * self.line.step
        inside = (s >= -half) & (s <= self.line.length + half)
        cols = np.clip((theta / (2 * np.pi) * self.bins).astype(np.int64), 0, self.bins - 1)
        return rows, cols, inside

    def mark(self, points: np.ndarray, unrolled=None) -> np.ndarray:
        """Bool (rows, bins): cells holding at least one of ``points``."""
        seen = np.zeros((self.rows, self.bins), bool)
        r, c, inside = self.cells(points, unrolled)
        seen[r[inside], c[inside]] = True
        return seen

    def judged_rows(self) -> np.ndarray:
        return (self.line.s >= self.margin) & (self.line.s <= self.line.length - self.margin)


def close_wrapped(mask: np.ndarray, radius: int) -> np.ndarray:
    """Morphological closing, wrapping around the angle axis (columns)."""
    if radius <= 0:
        return mask
    pad = radius * 2
    m = np.concatenate([mask[:, -pad:], mask, mask[:, :pad]], axis=1).astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_REPLICATE)
    return m[:, pad:-pad].astype(bool)


def wrapped_components(mask: np.ndarray) -> np.ndarray:
    """8-connected labels (0 = background) with the first and last column adjacent."""
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 2 or mask.shape[1] < 2:
        return labels
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    first, last = labels[:, 0], labels[:, -1]
    for r in range(mask.shape[0]):
        for dr in (-1, 0, 1):
            rr = r + dr
            if 0 <= rr < mask.shape[0] and first[r] and last[rr]:
                a, b = find(first[r]), find(last[rr])
                if a != b:
                    parent[max(a, b)] = min(a, b)
    roots = np.array([find(i) for i in range(n)])
    _, compact = np.unique(roots, return_inverse=True)
    return compact[labels]


RIM_CELLS = 2
"""How far out of a hole its rim is drawn, in cells of the unrolled grid."""


def rim_cells(rr: np.ndarray, cc: np.ndarray, rows: int, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """The cells ``RIM_CELLS`` out of the region (``rr``, ``cc``): its outer ring (angle wraps)."""
    lo, hi = max(0, int(rr.min()) - RIM_CELLS), min(rows, int(rr.max()) + RIM_CELLS + 1)
    region = np.zeros((hi - lo, bins), bool)
    region[rr - lo, cc] = True
    grown = region.copy()
    for _ in range(RIM_CELLS):
        step = grown | np.roll(grown, 1, 1) | np.roll(grown, -1, 1)
        step[1:] |= grown[:-1]
        step[:-1] |= grown[1:]
        inner, grown = grown, step
    ring = grown & ~inner
    r, c = np.nonzero(ring)
    return r + lo, c


def hole_grid(grid: UnrolledGrid, seen_points: np.ndarray, closing: int, unrolled=None) -> np.ndarray:
    """(rows, bins) uint8 of OUT_OF_RANGE / SEEN / UNSEEN for wall points marked as seen
    (``unrolled``: their ``Centreline.unroll``, when the caller has it already)."""
    seen = close_wrapped(grid.mark(seen_points, unrolled), closing)
    out = np.where(seen, SEEN, UNSEEN).astype(np.uint8)
    out[~grid.judged_rows()] = OUT_OF_RANGE
    return out


class HoleFinder:
    """Turns (mesh vertices, trajectory) into a HoleReport; keeps hole ids stable over updates.

    It lays the unrolled grid along the travelled path (a ``Survey``) and hands it to one of the two
    methods (``holes.method``): ``FrontierHoles`` (unseen space that opens into the lumen, in 3D) or
    ``UnrolledHoles`` (unseen cells of the unrolled wall)."""

    def __init__(self, cfg: HoleConfig, scale: float, mm_per_unit: float | None = None, units_source: str = "") -> None:
        """``mm_per_unit``: the map's metric scale when known (ground truth or a calibration,
        named by ``units_source``); None: the lumen prior (``cfg.lumen_diameter_mm`` over the
        lumen's diameter measured on the map)."""
        self.cfg, self.scale = cfg, scale
        self.mm_per_unit, self.units_source = mm_per_unit, units_source
        self.previous: list[tuple[Hole, set[int]]] = []
        """The last update's holes and their footprint cells (``match`` gives their ids on)."""
        self.used: set[int] = set()  # ids taken in this update
        self._index_of: list | None = None  # the ``previous`` that ``_index`` was made from
        self._index: tuple[np.ndarray, np.ndarray] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        self._next_id = 1
        self._walked: tuple[np.ndarray, list[int]] = (np.zeros((0, 3)), [])
        self.unrolls = UnrollCache()
        """What the last update unrolled, kept for the next (``find``'s ``keys``, the unseen cells)."""
        self.frontier = FrontierHoles(self)
        self.unrolled = UnrolledHoles(self)

    def grid_for(self, positions: np.ndarray, ups: np.ndarray) -> UnrolledGrid | None:
        """The unrolled grid along the travelled path (``travelled``: each place once);
        ``grid.line.poses`` are the indices of the poses it was built from."""
        cell = self.cfg.cell_rel * self.scale
        keep = self._travelled(positions)
        line = Centreline(positions[keep], ups[keep], cell, smooth=self.cfg.centreline_smooth_rel * self.scale)
        line.poses = keep
        if line.length < 2 * self.cfg.end_margin_rel * self.scale + 2 * cell:
            return None
        return UnrolledGrid(line, cell, self.cfg.angle_bins, self.cfg.end_margin_rel * self.scale)

    def _travelled(self, positions: np.ndarray) -> np.ndarray:
        """``travelled`` walked on from the last update's poses where they are unchanged (fused
        poses are not moved afterwards): at frame 5000 a full walk took 0.8 s an update."""
        done, kept = self._walked
        positions = np.asarray(positions, np.float64)
        n = len(done)
        if not (3 <= n <= len(positions) and np.array_equal(positions[:n], done)):
            n, kept = 0, []
        keep = travelled(positions, resume=(n, kept) if n else None)
        self._walked = (positions.copy(), keep.tolist())
        return keep

    def find(
        self,
        vertices: np.ndarray,
        wall_area: float,
        poses: np.ndarray,
        frames: np.ndarray,
        space=None,
        keys: np.ndarray | None = None,
    ) -> HoleReport:
        """``poses`` (N, 4, 4) T_world_cam of tracked frames with their ``frames`` indices;
        ``space``: the session's ``fusion.freespace.FreeSpace`` (``holes.method`` frontier);
        ``keys``: an int64 per vertex, the same for the same point in the next update's call
        (``fusion.volume.BlockMirror.samples``), so what was unrolled then is kept."""
        last = int(frames[-1]) if len(frames) else -1
        if len(poses) < 2:
            return HoleReport([], HoleReport.empty().coverage, last)
        positions, ups = poses[:, :3, 3], -poses[:, :3, 1]
        grid = self.grid_for(positions, ups)
        if grid is None:
            report = HoleReport.empty()
            report.frame = last
            return report
        self.unrolls.rebase(grid.line)
        # once: the nearest-sample search is most of the cost
        unrolled = grid.line.unroll(vertices) if keys is None else self.unrolls.unroll("wall", keys, vertices)
        cells = hole_grid(grid, vertices, self.cfg.closing, unrolled)
        _, _, radius_v, rows_v = unrolled
        survey = Survey(
            grid,
            cells,
            unrolled,
            self.radius_by_row(grid, rows_v, radius_v),
            self.outer_radius_by_row(grid, rows_v, radius_v),
            float(wall_area),
            poses,
            frames,
            last,
        )
        self.used = set()
        if self.cfg.method == "frontier" and space is not None:
            report = self.frontier.report(survey, space)
        else:
            report = self.unrolled.report(survey)
        return self.in_cm(report, grid, survey.outer)

    def keep(self, holes: list[Hole], footprints: list[set[int]]) -> list[Hole]:
        """This update's holes and their footprint cells, for the next update's ids; largest first."""
        self.previous = list(zip(holes, footprints))
        return sorted(holes, key=lambda h: h.area, reverse=True)

    def judged(self, grid: UnrolledGrid) -> dict:
        """``judged``: whether the travelled segment is long enough for a coverage figure
        (``holes.judged_min_rel``), and its ``judged_length`` (map units)."""
        length = max(0.0, grid.line.length - 2 * grid.margin)
        return {"judged": bool(length >= self.cfg.judged_min_rel * self.scale), "judged_length": length}

    def outer_radius_by_row(self, grid: UnrolledGrid, rows: np.ndarray, r: np.ndarray, q: float = 0.9) -> np.ndarray:
        """The wall's outer radius along the path: the ``q`` quantile of the wall points' radius
        in each row (folds stand inside it), filled in along the path where a row has none."""
        if len(r) == 0:
            return np.full(grid.rows, self.scale)
        order = np.argsort(
            rows + r / (float(r.max()) * 1.0001 + 1e-30)
        )  # by row, then radius (one sort: lexsort took 4x longer)
        rows_s, r_s = rows[order], r[order]
        starts = np.searchsorted(rows_s, np.arange(grid.rows))
        ends = np.searchsorted(rows_s, np.arange(grid.rows), side="right")
        have = ends > starts
        pick = np.where(have, starts + (q * np.maximum(ends - starts - 1, 0)).astype(np.int64), 0)
        values = np.where(have, r_s[np.minimum(pick, len(r_s) - 1)], np.nan)
        idx = np.arange(grid.rows)
        return np.interp(idx, idx[have], values[have])

    def in_cm(self, report: HoleReport, grid: UnrolledGrid, outer: np.ndarray) -> HoleReport:
        """Every hole's size and distance in cm, and the scale's source in ``report.units``."""
        judged = grid.judged_rows()
        diameter = 2 * float(np.median(outer[judged] if judged.any() else outer))
        if self.mm_per_unit is not None:
            mm, source = float(self.mm_per_unit), self.units_source or "calibration"
        else:
            mm = self.cfg.lumen_diameter_mm / diameter if diameter > 0 else float("nan")
            source = (
                f"lumen prior: the lumen measured {diameter:.4g} units across "
                f"on the map, taken as {self.cfg.lumen_diameter_mm:g} mm"
            )
        for h in report.holes:
            h.area_cm2, h.distance_cm, h.length_cm = h.area * mm**2 / 100, h.distance * mm / 10, h.length * mm / 10
        report.units = {"mm_per_unit": mm, "source": source, "lumen_diameter": diameter}
        return report

    def radius_by_row(self, grid: UnrolledGrid, rows: np.ndarray, r: np.ndarray) -> np.ndarray:
        default = float(np.median(r)) if len(r) else self.scale
        sums = np.bincount(rows, weights=r, minlength=grid.rows)
        counts = np.bincount(rows, minlength=grid.rows)
        have = counts > 0
        if not have.any():
            return np.full(grid.rows, default)
        means = np.where(have, sums / np.maximum(counts, 1), np.nan)
        idx = np.arange(grid.rows)
        return np.interp(idx, idx[have], means[have])

    def hole(
        self, survey: Survey, rr: np.ndarray, cc: np.ndarray, radius: np.ndarray, area: float, flat: set[int]
    ) -> Hole:
        """The hole of unrolled cells (``rr``, ``cc``) at ``radius`` by row, with its id matched to
        the last update's by the footprint cells ``flat``."""
        grid, poses, frames, last, wall_area = survey.grid, survey.poses, survey.frames, survey.last, survey.wall_area
        dtheta = 2 * np.pi / grid.bins
        theta = (cc + 0.5) * dtheta
        mean_theta = float(np.mod(np.arctan2(np.sin(theta).mean(), np.cos(theta).mean()), 2 * np.pi))
        s_mid = float(grid.line.s[rr].mean())
        r_mid = float(radius[rr].mean())
        center = grid.line.wall_point(s_mid, mean_theta, r_mid)
        k = int(grid.line.poses[int(np.argmin(np.abs(grid.line.frame_s - s_mid)))])
        T = poses[k]
        d_cam = T[:3, :3].T @ (center - T[:3, 3])
        phi = np.degrees(np.arctan2(d_cam[0], -d_cam[1])) % 360.0
        clock = int(round(phi / 30.0)) % 12 or 12
        pick = np.linspace(0, len(rr) - 1, min(64, len(rr))).astype(int)
        points = grid.line.wall_points(rr[pick], (cc[pick] + 0.5) * dtheta, radius[rr[pick]]).tolist()
        ring_r, ring_c = rim_cells(rr, cc, grid.rows, grid.bins)
        pick = np.linspace(0, len(ring_r) - 1, min(48, len(ring_r))).astype(int)
        rim = grid.line.wall_points(ring_r[pick], (ring_c[pick] + 0.5) * dtheta, radius[ring_r[pick]]).tolist()
        span = np.unique(cc)
        hole_id, first = self._match(flat, last)
        return Hole(
            id=hole_id,
            center=center.tolist(),
            area=area,
            area_fraction=area / wall_area if wall_area > 0 else 0.0,
            clock=clock,
            distance=s_mid,
            length=float((rr.max() - rr.min() + 1) * grid.cell),
            arc_deg=float(len(span) * 360.0 / grid.bins),
            frame=int(frames[k]),
            first_seen_frame=first,
            points=points,
            rim=rim,
        )

    def _match(self, flat: set[int], last: int) -> tuple[int, int]:
        """The id of the last update's hole that shares the most footprint cells with ``flat`` (the
        first such, among those not taken yet in this update), or a new id."""
        if self._index_of is not self.previous:  # every earlier footprint cell with its hole, sorted once
            cells = [np.fromiter(c, np.int64, len(c)) for _, c in self.previous]
            every = np.concatenate(cells) if cells else np.zeros(0, np.int64)
            owner = np.repeat(np.arange(len(cells)), [len(c) for c in cells])
            order = np.argsort(every, kind="stable")
            self._index, self._index_of = (every[order], owner[order]), self.previous
        every, owner = self._index
        q = np.fromiter(flat, np.int64, len(flat))
        lo, hi = np.searchsorted(every, q, "left"), np.searchsorted(every, q, "right")
        lens = hi - lo
        shared = np.repeat(lo - (np.cumsum(lens) - lens), lens) + np.arange(int(lens.sum()))
        counts = np.bincount(owner[shared], minlength=len(self.previous))
        counts[[i for i, (hole, _) in enumerate(self.previous) if hole.id in self.used]] = 0
        best = self.previous[int(np.argmax(counts))][0] if len(counts) and counts.max() > 0 else None
        if best is not None:
            self.used.add(best.id)
            return best.id, best.first_seen_frame
        self._next_id += 1
        self.used.add(self._next_id - 1)
        return self._next_id - 1, last


@dataclass
class Survey:
    """What both hole-finding methods read: the unrolled grid along the travelled path and the
    map's wall on it."""

    grid: UnrolledGrid
    cells: np.ndarray
    """(rows, bins) uint8 OUT_OF_RANGE / SEEN / UNSEEN of the map's wall (``hole_grid``)."""
    unrolled: tuple
    """The wall vertices' ``Centreline.unroll``: (s, theta, radius, rows)."""
    radius: np.ndarray
    """The wall's mean radius by row."""
    outer: np.ndarray
    """The wall's outer radius by row (folds stand inside it)."""
    wall_area: float
    poses: np.ndarray
    frames: np.ndarray
    last: int
    """The newest frame's index."""


class FrontierHoles:
    """``holes.method`` frontier: holes as clusters of frontier cells (``fusion.freespace``) inside
    the travelled segment and toward the wall (radius at least ``radial_min`` of the wall's there).

    A frontier lies where the unseen space opens into the lumen, up to a fold's height off the
    unseen wall itself; each hole is therefore drawn on the wall (its cells' path distance and
    angle at the wall's outer radius there) and sized by that footprint on the unrolled wall, the
    area the unseen wall covers whichever way it folds. Coverage is the travelled wall's area in
    the map against it plus the holes' footprints (every cluster, however small); the unrolled
    ``cells`` stay the report's picture."""

    def __init__(self, finder: HoleFinder) -> None:
        self.finder, self.cfg = finder, finder.cfg
        self.clusters: KeptClusters | None = None  # the unseen cells' clusters, kept across updates

    def report(self, survey: Survey, space) -> HoleReport:
        grid, radius, outer, scale = survey.grid, survey.radius, survey.outer, self.finder.scale
        steps = int(np.ceil(self.cfg.shadow_rel * scale / space.cell))
        pts = space.shadow(steps) if steps > 0 else space.frontier()
        keys = cell_keys(np.floor(pts / space.cell))
        s, theta, r, rows = self.finder.unrolls.unroll("space", keys, pts)
        judged_s = (
            (s >= grid.margin)
            & (s <= grid.line.length - grid.margin)
            & (np.abs(s - grid.line.s[rows]) <= grid.line.step)
        )
        keep = judged_s & (r >= self.cfg.radial_min * radius[rows]) & (r <= outer[rows] + space.cell)
        pts, keys, s, theta, r, rows = pts[keep], keys[keep], s[keep], theta[keep], r[keep], rows[keep]
        at_wall = r >= outer[rows] - 2 * space.cell  # the unseen space where it meets the wall's outer radius
        dtheta = 2 * np.pi / grid.bins
        cols = np.clip((theta / dtheta).astype(np.int64), 0, grid.bins - 1)
        unseen = np.zeros((grid.rows, grid.bins), bool)
        holes, kept = [], []
        if len(pts):
            if self.clusters is None or self.clusters.cell != space.cell:
                self.clusters = KeptClusters(self.cfg.frontier_link, space.cell)
            labels = self.clusters.labels(keys, pts)
            unseen[rows[at_wall], cols[at_wall]] = True
            for label in range(int(labels.max()) + 1):
                member = np.nonzero(labels == label)[0]
                foot = np.unique(rows[member] * grid.bins + cols[member])
                fr, fc = foot // grid.bins, foot % grid.bins
                area = float(np.sum(grid.cell * outer[fr] * dtheta))
                if area < self.cfg.min_area_rel * scale**2:
                    continue
                hole = self.finder.hole(survey, fr, fc, outer, area, set(foot.tolist()))
                if self.cfg.hole_points == "space":  # the unseen cells themselves, in the pocket
                    pick = np.linspace(0, len(member) - 1, min(64, len(member))).astype(int)
                    hole.points = pts[member[pick]].astype(np.float64).tolist()
                holes.append(hole)
                kept.append(set(foot.tolist()))
        holes = self.finder.keep(holes, kept)
        # coverage by area, the way the phantom's truth counts it: the seen wall of the travelled
        # segment (the map's area there) against it plus the unseen wall's footprint
        judged = grid.judged_rows()
        s_v, rows_v = survey.unrolled[0], survey.unrolled[3]
        beside = judged[rows_v] & (np.abs(s_v - grid.line.s[rows_v]) <= grid.line.step)
        seen_area = survey.wall_area * (float(beside.mean()) if len(rows_v) else 0.0)
        if (
            self.cfg.unseen_area == "frontier"
        ):  # "auto" is decided by the Reconstruction (fusion.config.resolve_unseen_area)
            # the frontier's own surface: the faces where seen free space meets unseen space, the
            # opening through which the unseen wall would have been seen
            unseen_area = float(space.free_faces(pts[judged[rows]]).sum()) * space.cell**2 if len(pts) else 0.0
        else:
            cell_area = (grid.cell * outer * dtheta)[:, None]
            unseen &= judged[:, None]
            looked = self.looked(grid, space, radius, outer) & unseen
            seen_area += float(np.sum(looked * cell_area))  # looked at, too obliquely to fuse
            unseen_area = float(np.sum((unseen & ~looked) * cell_area))
        coverage = {
            "fraction": float(seen_area / (seen_area + unseen_area)) if seen_area + unseen_area > 0 else 0.0,
            **self.finder.judged(grid),
            "seen_area": seen_area,
            "unseen_area": unseen_area,
            "holes": len(holes),
            "hole_area": float(sum(h.area for h in holes)),
            "wall_area": survey.wall_area,
            "path_length": grid.line.length,
        }
        return HoleReport(holes, coverage, survey.last, survey.cells)

    def looked(self, grid, space, radius, outer) -> np.ndarray:
        """The unrolled cells (rows, bins) holding wall the camera looked at without fusing it
        (``FreeSpace.looked``), by ``holes.looked``."""
        cells = np.zeros((grid.rows, grid.bins), bool)
        if self.cfg.looked == "off":
            return cells
        pts = space.looked()
        if not len(pts):
            return cells
        s, theta, r, rows = grid.line.unroll(pts)
        keep = (np.abs(s - grid.line.s[rows]) <= grid.line.step) & (r <= outer[rows] + space.cell)
        keep &= r >= (outer[rows] - 2 * space.cell if self.cfg.looked == "wall" else self.cfg.radial_min * radius[rows])
        dtheta = 2 * np.pi / grid.bins
        cells[rows[keep], np.clip((theta[keep] / dtheta).astype(np.int64), 0, grid.bins - 1)] = True
        return cells


class UnrolledHoles:
    """``holes.method`` unrolled: holes as the 8-connected unseen cells of the unrolled wall."""

    def __init__(self, finder: HoleFinder) -> None:
        self.finder, self.cfg = finder, finder.cfg

    def report(self, survey: Survey) -> HoleReport:
        grid, cells, radius = survey.grid, survey.cells, survey.radius
        labels = wrapped_components(cells == UNSEEN)
        dtheta = 2 * np.pi / grid.bins
        holes, kept = [], []
        for label in range(1, int(labels.max()) + 1):
            rr, cc = np.nonzero(labels == label)
            area = float(np.sum(grid.cell * radius[rr] * dtheta))
            if area < self.cfg.min_area_rel * self.finder.scale**2:
                continue
            flat = set((rr * grid.bins + cc).tolist())
            holes.append(self.finder.hole(survey, rr, cc, radius, area, flat))
            kept.append(flat)
        holes = self.finder.keep(holes, kept)
        judged = cells != OUT_OF_RANGE
        coverage = {
            "fraction": float((cells == SEEN).sum() / max(1, judged.sum())),
            **self.finder.judged(grid),
            "holes": len(holes),
            "hole_area": float(sum(h.area for h in holes)),
            "wall_area": survey.wall_area,
            "path_length": grid.line.length,
        }
        return HoleReport(holes, coverage, survey.last, cells)
