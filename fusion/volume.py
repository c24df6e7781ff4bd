"""Coloured TSDF fusion on Open3D's tensor ``VoxelBlockGrid``, with a bounded block budget.

The per-frame path (``integrate``, ``render``) touches only the blocks in the camera's
frustum. Mesh extraction holds Python's GIL for hundreds of milliseconds on a large map, so
it cannot share a process with the per-frame path: ``take_touched`` hands over just the
blocks changed since the last call (a few MB a second), and a ``BlockMirror`` in the mesher
process (``fusion/mesher.py``) folds them into its own copy of the grid and extracts there.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c

from colde_core.geometry import backproject, invert_pose
from fusion.config import VolumeConfig

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # range-map reallocation chatter

ATTRS = ("tsdf", "weight", "color")
DEVICE = o3c.Device("CPU:0")


def _grid(voxel: float, resolution: int, capacity: int) -> o3d.t.geometry.VoxelBlockGrid:
    return o3d.t.geometry.VoxelBlockGrid(
        ATTRS, (o3c.float32, o3c.float32, o3c.float32), ((1), (1), (3)), voxel, resolution, capacity, DEVICE
    )


def _tensor(a: np.ndarray) -> o3c.Tensor:
    return o3c.Tensor(np.ascontiguousarray(a))


@dataclass
class Rendered:
    """The model seen from a camera: per-pixel depth (0 = nothing), world points and normals."""

    depth: np.ndarray  # (h, w) float32
    points_world: np.ndarray  # (h, w, 3) float32
    normals_world: np.ndarray  # (h, w, 3) float32
    color: np.ndarray  # (h, w, 3) float32 in [0, 1], the fused colour
    K: np.ndarray  # (3, 3) of the rendered size


class TSDFVolume:
    """One map segment. Lengths in depth units; ``scale`` is the session's depth scale."""

    def __init__(
        self,
        cfg: VolumeConfig,
        scale: float,
        budget: int | None = None,
        preallocate: bool = False,
        mm_per_unit: float | None = None,
    ) -> None:
        """``mm_per_unit``: the map's metric scale when known (the far limit is then in mm)."""
        self.cfg, self.scale = cfg, float(scale)
        self.last_fused: np.ndarray | None = None
        self.last_looked: np.ndarray | None = None
        self.budget = cfg.max_blocks if budget is None else int(budget)
        """Blocks this segment may hold (the session's budget less its other segments')."""
        self.voxel = cfg.voxel_rel * self.scale
        self.depth_min = cfg.depth_min_rel * self.scale
        self.depth_max = cfg.depth_max(self.scale, mm_per_unit)
        # preallocate: the whole budget now, so the hash map never doubles mid-stream (VolumeConfig.preallocate)
        self.grid = _grid(
            self.voxel, cfg.block_resolution, max(1, self.budget if preallocate else min(4096, self.budget))
        )
        self._touched: list[o3c.Tensor] = []
        self._blocks = 0  # the hash map's size after the last change (``blocks``)
        self._warm = False
        self.full = False
        """True once the block budget is spent: new wall is no longer added (the map is kept)."""

    # -- per-frame path -------------------------------------------------------------------------
    def _images(self, depth: np.ndarray, rgb: np.ndarray | None):
        d = o3d.t.geometry.Image(_tensor(depth.astype(np.float32, copy=False)))
        c = None if rgb is None else o3d.t.geometry.Image(_tensor(rgb.astype(np.float32) * np.float32(1 / 255)))
        return d, c

    def frustum_blocks(self, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> o3c.Tensor:
        d, _ = self._images(depth, None)
        return self.grid.compute_unique_block_coordinates(
            d,
            _tensor(K.astype(np.float64)),
            _tensor(invert_pose(T_world_cam)),
            1.0,
            self.depth_max,
            self.cfg.trunc_voxels,
        )

    def integrable(self, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
        """The pixels a frame may fuse: depth within range and, with a view-angle limit, surface
        that faces the camera closely enough."""
        keep = (depth >= self.depth_min) & (depth <= self.depth_max)
        if self.cfg.max_view_angle_deg is not None:
            keep &= _facing(depth, K, self.cfg.slope_px) >= np.cos(np.radians(self.cfg.max_view_angle_deg))
        return keep

    def integrate(self, depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> int:
        """Fuse one frame; returns how many blocks the map holds. Depth outside range is skipped."""
        keep = self.integrable(depth, K)
        in_range = (depth >= self.depth_min) & (depth <= self.depth_max)
        # what the camera looked at within range but did not fuse (too oblique): wall it saw, for
        # the coverage figure (fusion.holes), never for the map or the free space
        self.last_looked = np.where(in_range & ~keep, depth, 0).astype(np.float32)
        depth = np.where(keep, depth, 0).astype(np.float32)
        self.last_fused = depth  # what this frame fused (out of range, too oblique: 0), for the free-space grid
        d, c = self._images(depth, rgb)
        K64, T_cam_world = _tensor(K.astype(np.float64)), _tensor(invert_pose(T_world_cam))
        blocks = self.grid.compute_unique_block_coordinates(
            d, K64, T_cam_world, 1.0, self.depth_max, self.cfg.trunc_voxels
        )
        size = self.grid.hashmap().size()
        if size + blocks.shape[0] > self.budget:
            # Budget spent: integrate only into blocks that already exist.
            self.full = True
            _, found = self.grid.hashmap().find(blocks)
            blocks = blocks[found]
            if blocks.shape[0] == 0:
                return self._count()
        self.grid.integrate(blocks, d, c, K64, K64, T_cam_world, 1.0, self.depth_max, self.cfg.trunc_voxels)
        self._touched.append(blocks)
        return self._count()

    def _count(self) -> int:
        self._blocks = self.grid.hashmap().size()
        return self._blocks

    def _warm_up(self, K: np.ndarray, width: int, height: int) -> None:
        """Open3D's ray caster sizes its range-map buffer on demand, and the call that finds it
        too small renders only part of the view. Grow it once, with a dense slab of blocks in
        front of the camera, before the first real render."""
        r = np.arange(-12, 13)
        z = np.arange(1, 16)
        coords = np.stack(np.meshgrid(r, r, z, indexing="ij"), -1).reshape(-1, 3).astype(np.int32)
        self.grid.ray_cast(
            block_coords=_tensor(coords),
            intrinsic=_tensor(K.astype(np.float64)),
            extrinsic=_tensor(np.eye(4)),
            width=width,
            height=height,
            render_attributes=["depth"],
            depth_scale=1.0,
            depth_min=self.depth_min,
            depth_max=self.depth_max * 1.2,
            weight_threshold=self.cfg.weight_threshold,
            trunc_voxel_multiplier=self.cfg.trunc_voxels,
            range_map_down_factor=8,
        )
        self._warm = True

    def render(self, K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray, blocks: o3c.Tensor) -> Rendered:
        """Ray-cast the model at a pose (the frustum ``blocks`` from ``frustum_blocks``).

        Open3D returns the vertex and normal maps in the *camera* frame; they are moved to the
        world frame here."""
        if not self._warm:
            self._warm_up(K, width, height)
        out = self.grid.ray_cast(
            block_coords=blocks,
            intrinsic=_tensor(K.astype(np.float64)),
            extrinsic=_tensor(invert_pose(T_world_cam)),
            width=width,
            height=height,
            render_attributes=["depth", "vertex", "normal", "color"],
            depth_scale=1.0,
            depth_min=self.depth_min,
            depth_max=self.depth_max * 1.2,
            weight_threshold=self.cfg.weight_threshold,
            trunc_voxel_multiplier=self.cfg.trunc_voxels,
            range_map_down_factor=8,
        )
        depth = out["depth"].numpy()[..., 0]
        R, t = T_world_cam[:3, :3].astype(np.float32), T_world_cam[:3, 3].astype(np.float32)
        points = out["vertex"].numpy() @ R.T + t
        normals = out["normal"].numpy() @ R.T
        return Rendered(depth, points, normals, out["color"].numpy(), K)

    @property
    def blocks(self) -> int:
        """Blocks held, as counted after the last change: safe to read without the map's lock."""
        return self._blocks

    # -- hand-over to the mesher ---------------------------------------------------------------
    @property
    def touched(self) -> bool:
        """Whether blocks were integrated since the last ``take_touched``."""
        return bool(self._touched)

    def take_touched(self, limit: int | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
        """Keys (n, 3) int32 and values (tsdf, weight, color) of blocks integrated since the last
        call; at most ``limit`` of them (the copy is on the frame path), the rest stay for the next."""
        if not self._touched:
            return np.zeros((0, 3), np.int32), []
        keys = self._touched[0] if len(self._touched) == 1 else o3c.concatenate(self._touched, 0)
        keys = unique_keys(keys.numpy())
        self._touched = []
        if limit is not None and len(keys) > limit:
            keys, rest = keys[:limit], keys[limit:]
            self._touched = [_tensor(rest)]
        keys = _tensor(keys)
        hm = self.grid.hashmap()
        index, found = hm.find(keys)
        keys, index = keys[found], index[found].to(o3c.int64)
        return keys.numpy(), _gather(hm, index.numpy())

    def all_blocks(self) -> tuple[np.ndarray, list[np.ndarray]]:
        """Every block (keys, values), for a snapshot or a fresh mirror."""
        hm = self.grid.hashmap()
        index = hm.active_buf_indices().to(o3c.int64).numpy()
        return np.take(hm.key_tensor().numpy(), index, axis=0), _gather(hm, index)

    # -- persistence ----------------------------------------------------------------------------
    def load_blocks(self, keys: np.ndarray, values: list[np.ndarray]) -> None:
        """Restore blocks (from ``all_blocks``); they count as touched, so the mesher gets them."""
        if len(keys):
            insert_blocks(self.grid, keys, values)
            self._touched.append(_tensor(keys.astype(np.int32)))
            self._count()


def _facing(depth: np.ndarray, K: np.ndarray, s: int) -> np.ndarray:
    """|cos| of the angle between each pixel's view ray and the surface normal of its depth,
    the normal from central differences ``s`` pixels apart (the border copies its neighbours)."""
    s = min(s, (min(depth.shape) - 1) // 2)
    if s < 1:
        return np.ones(depth.shape, np.float32)  # too small a frame to read a slope: all facing
    p = np.moveaxis(backproject(depth.astype(np.float32), K), -1, 0)  # (3, h, w)
    c = p[:, s:-s, s:-s]
    ax, ay, az = p[:, s:-s, 2 * s :] - p[:, s:-s, : -2 * s]  # along the row
    bx, by, bz = p[:, 2 * s :, s:-s] - p[:, : -2 * s, s:-s]  # along the column
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    dot = np.abs(nx * c[0] + ny * c[1] + nz * c[2])
    cos = dot / (np.sqrt((nx * nx + ny * ny + nz * nz) * (c * c).sum(0)) + 1e-12)
    return np.pad(cos, s, mode="edge")


def unique_keys(keys: np.ndarray) -> np.ndarray:
    """Distinct rows of (n, 3) integer keys (|coordinate| < 2^20), in sorted order: one int64 per
    key and a 1-D unique (np.unique with axis=0 sorts rows as records, several times slower)."""
    return keys[_first_of_each(keys)] if len(keys) else keys.reshape(0, 3)


def _first_of_each(keys: np.ndarray) -> np.ndarray:
    k = keys.astype(np.int64) + (1 << 20)  # 21 bits an axis
    _, first = np.unique((k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2], return_index=True)
    return first


def _gather(hm, index: np.ndarray) -> list[np.ndarray]:
    """Copies of the value rows at buffer ``index``. numpy's ``take`` on the buffers' shared-memory
    views: Open3D's own tensor indexing took 14 x longer (72 ms against 5 for 1200 blocks)."""
    return [np.take(hm.value_tensor(i).numpy(), index, axis=0) for i in range(len(ATTRS))]


def insert_blocks(grid: o3d.t.geometry.VoxelBlockGrid, keys: np.ndarray, values: list[np.ndarray]) -> None:
    """Insert or overwrite blocks (grows the grid's hash map as needed)."""
    k = _tensor(keys.astype(np.int32, copy=False))
    grid.hashmap().erase(k)
    grid.hashmap().insert(k, [_tensor(v.astype(np.float32, copy=False)) for v in values])


_EXTRACTIONS = itertools.count(1)
"""Serial numbers of chunk extractions in this process (the high bits of the samples' keys)."""
_CORNERS = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3).astype(np.int32)


class BlockMirror:
    """A copy of one segment's grid, fed with ``take_touched`` hand-overs; extracts the mesh.

    The mesh is kept per chunk of ``chunk`` x ``chunk`` x ``chunk`` blocks, and an update
    re-extracts only the chunks whose blocks (or the blocks just past their far faces, which
    marching cubes reads) changed: the cost follows the camera, not the size of the map."""

    def __init__(
        self, cfg: VolumeConfig, scale: float, chunk: int = 4, sample_spacing: float | None = None, capacity: int = 4096
    ) -> None:
        """``capacity``: blocks the hash map holds before it grows. Open3D grows a full map by
        rehashing all of it (4.3 s at 38 000 blocks on this machine, in the mesher's update), so
        the first segment's mirror is made with the segment's whole budget (``MeshState``)."""
        self.cfg, self.chunk = cfg, int(chunk)
        self.sample_spacing = sample_spacing
        """``samples()`` keeps one vertex per cube of this edge (None: every vertex)."""
        self._samples: dict[tuple[int, int, int], np.ndarray] = {}
        self._sample_keys: dict[tuple[int, int, int], np.ndarray] = {}
        self._areas: dict[tuple[int, int, int], float] = {}
        self._fresh: set[tuple[int, int, int]] = set()
        self.voxel = cfg.voxel_rel * scale
        self.grid = _grid(self.voxel, cfg.block_resolution, max(1, int(capacity)))
        self.chunk_size = self.voxel * cfg.block_resolution * self.chunk
        self._dirty = np.zeros((0, 3), np.int64)
        self._parts: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.full_share = 0.5
        """When the chunks to redo hold more than this share of the blocks, extract everything."""
        self.extractions = {"full": 0, "partial": 0}

    def update(self, keys: np.ndarray, values: list[np.ndarray]) -> None:
        if len(keys):
            insert_blocks(self.grid, keys, values)
            # a cell of block b reads b + (0|1, 0|1, 0|1): a changed block changes the cells of b - those
            owners = (keys.astype(np.int64)[:, None, :] - _CORNERS[None]).reshape(-1, 3)
            self._dirty = np.concatenate([self._dirty, np.floor_divide(owners, self.chunk)])

    @property
    def blocks(self) -> int:
        return self.grid.hashmap().size()

    def _refresh(self) -> None:
        """Re-extract the dirty chunks: their blocks plus a one-block border, in one scratch grid."""
        if not len(self._dirty):
            return
        chunks = unique_keys(self._dirty)
        self._dirty = np.zeros((0, 3), np.int64)
        c = self.chunk
        span = np.stack(np.meshgrid(*[np.arange(c + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
        wanted = unique_keys((chunks[:, None, :] * c + span[None]).reshape(-1, 3)).astype(np.int32)
        hm = self.grid.hashmap()
        index, found = hm.find(_tensor(wanted))
        found = found.numpy()
        dirty = set(map(tuple, chunks.tolist()))
        if found.sum() > self.full_share * self.blocks:
            # most of the map changed (a short clip, a restore): one extraction of everything
            self._parts.clear()
            self._samples.clear()
            self._sample_keys.clear()
            self._areas.clear()
            v, t, col = _extract(self.grid, self.cfg.weight_threshold)
            dirty = None
            self.extractions["full"] += 1
        else:
            for key in dirty:
                self._parts.pop(key, None)
                self._samples.pop(key, None)
                self._sample_keys.pop(key, None)
                self._areas.pop(key, None)
            if not found.any():
                return
            scratch = _grid(self.voxel, self.cfg.block_resolution, int(found.sum()))
            insert_blocks(scratch, wanted[found], _gather(hm, index.numpy()[found].astype(np.int64)))
            v, t, col = _extract(scratch, self.cfg.weight_threshold)
            self.extractions["partial"] += 1
        if not len(t):
            return
        # each triangle lies inside the cell that made it, so its centroid names its chunk
        owner = np.floor(v[t].mean(axis=1) / self.chunk_size).astype(np.int64)
        order = np.lexsort(owner.T[::-1])
        owner, t = owner[order], t[order]
        starts = np.flatnonzero(np.r_[True, np.any(owner[1:] != owner[:-1], axis=1), True])
        for a, b in zip(starts[:-1], starts[1:]):
            key = tuple(owner[a].tolist())
            if dirty is not None and key not in dirty:
                continue  # a border block's cells: its own chunk keeps them
            used, local = np.unique(t[a:b], return_inverse=True)
            self._parts[key] = (v[used], local.reshape(-1, 3).astype(np.int32), col[used])
            self._samples[key] = _thin(v[used], self.sample_spacing)
            self._sample_keys[key] = (next(_EXTRACTIONS) << 24) | np.arange(len(self._samples[key]), dtype=np.int64)
            self._areas[key] = _area(v[used], self._parts[key][1])
            self._fresh.add(key)

    def samples(self) -> np.ndarray:
        """Wall points for the hole finder: the mesh vertices thinned to one per
        ``sample_spacing`` cube, kept per chunk, so an update thins only what changed."""
        self._refresh()
        return np.concatenate(list(self._samples.values())) if self._samples else np.zeros((0, 3), np.float32)

    def sample_parts(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """``samples`` per chunk, each with an int64 key per sample: unique in this process and
        kept while its chunk is not extracted again (``HoleFinder.find`` keeps what it unrolled
        by them)."""
        self._refresh()
        return [(self._samples[k], self._sample_keys[k]) for k in self._samples]

    def fresh_samples(self) -> np.ndarray:
        """The samples of the chunks extracted since the last call (``samples`` refreshes first)."""
        self._refresh()
        keys, self._fresh = self._fresh, set()
        parts = [self._samples[k] for k in keys if k in self._samples]
        return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)

    def area(self) -> float:
        """The mesh's surface area, summed per chunk (each computed when its chunk was extracted)."""
        self._refresh()
        return float(sum(self._areas.values()))

    def parts(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The mesh per chunk, (vertices, triangles, colours) each (``assemble`` joins them)."""
        self._refresh()
        return list(self._parts.values())

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vertices (n, 3) float32, triangles (m, 3) int32, vertex colours (n, 3) float32 in [0, 1]."""
        self._refresh()
        if not self._parts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
        return assemble(list(self._parts.values()))


def assemble(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One mesh from (vertices, triangles, colours) parts, written into arrays made once (at
    frame 5000 of a long run, concatenating per-part int64 index copies took 0.35 s an update)."""
    if not parts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
    nv, nt = sum(len(p[0]) for p in parts), sum(len(p[1]) for p in parts)
    vertices, colors = np.empty((nv, 3), np.float32), np.empty((nv, 3), np.float32)
    triangles = np.empty((nt, 3), np.int32)
    v0 = t0 = 0
    for v, t, c in parts:
        vertices[v0 : v0 + len(v)] = v
        colors[v0 : v0 + len(v)] = c
        np.add(t, np.int32(v0), out=triangles[t0 : t0 + len(t)], casting="unsafe")
        v0, t0 = v0 + len(v), t0 + len(t)
    return vertices, triangles, colors


def _area(vertices: np.ndarray, triangles: np.ndarray) -> float:
    if len(triangles) == 0:
        return 0.0
    a, b, c = (vertices[triangles[:, k]].astype(np.float64) for k in range(3))
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def _thin(points: np.ndarray, spacing: float | None) -> np.ndarray:
    if spacing is None or len(points) == 0:
        return points
    return points[_first_of_each(np.floor(points / spacing).astype(np.int64))]


def _extract(grid, weight_threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if grid.hashmap().size() == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
    m = grid.extract_triangle_mesh(weight_threshold=weight_threshold)
    if "positions" not in m.vertex or m.vertex.positions.shape[0] == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
    colors = (
        m.vertex.colors.numpy() if "colors" in m.vertex else np.full((m.vertex.positions.shape[0], 3), 0.7, np.float32)
    )
    return m.vertex.positions.numpy(), m.triangle.indices.numpy().astype(np.int32), np.clip(colors, 0, 1)


class EarlyVolume:
    """A first map segment allocated on a thread of its own. Allocating the whole block budget
    holds the GIL for about 0.25 s (600 MiB): at a live session's first frame that stalled the
    answers, so the session starts it when it is made, at the depth scale it expects."""

    def __init__(self, cfg: VolumeConfig, scale: float, mm_per_unit: float | None) -> None:
        self._made: list[TSDFVolume] = []
        self._thread = threading.Thread(
            target=lambda: self._made.append(TSDFVolume(cfg, scale, preallocate=True, mm_per_unit=mm_per_unit)),
            name="colde-allocate",
            daemon=True,
        )
        self._thread.start()

    def take(self, scale: float) -> TSDFVolume | None:
        """The volume, once allocated, if it was made at ``scale`` (a first frame of another scale
        allocates again)."""
        self._thread.join()
        return self._made[0] if self._made and self._made[0].scale == float(scale) else None

    def cancel(self) -> None:
        """Wait for the allocation and let it go."""
        self._thread.join()
        self._made = []
