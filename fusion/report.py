"""The withdrawal report: what was surveyed, what was missed and where, how long and how fast.

A ``Timeline`` records, as a session goes, every frame's status and time, the coverage after
each map update and a small picture of every few frames. ``withdrawal_report`` turns it, the
latest hole report and the trajectory into the report's content (``GET /v1/sessions/{id}/report.json``);
``fusion.report_page`` lays the same content out as one self-contained HTML page.
"""

from __future__ import annotations

import base64
import threading
import warnings
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from colde_core.geometry import invert_pose, project, transform_points
from colde_core.types import Intrinsics
from fusion.holes import HoleReport

SPAN_STATES = ("lost", "skipped", "dropped")
STATUSES = ("tracked", "lost", "skipped", "dropped", "rejected")
MERGE_S = 0.5
"""Frames of one state closer than this in time make one span."""
SPEED_BIN_S = 1.0
"""The speed series' step: the camera's displacement over each second of tracked frames."""
OUTLINE = (255, 230, 0)
NEAR_DIAMETERS = 1.0
"""A hole is in a frame's view when nearer than this many lumen diameters (the wall the survey counts)."""
UNSAID = {
    "dropped": "the service was behind: a newer frame took its place in the queue",
    "lost": "tracking lost",
    "skipped": "no geometry in the frame",
}


class Timeline:
    """Every answered frame's (index, time, status, reason), the coverage after each map update,
    and a JPEG of every ``thumb_every``-th usable frame, at most ``max_thumbs`` (thinned by half
    when full). Times are seconds of the caller's clock; the report counts from the first frame.
    Any thread may record."""

    def __init__(
        self, thumb_every: int = 5, thumb_width: int = 192, max_thumbs: int = 1200, keep_pictures: bool = True
    ) -> None:
        self.thumb_every, self.thumb_width, self.max_thumbs = thumb_every, thumb_width, max_thumbs
        self.keep_pictures = keep_pictures
        self.frames: dict[int, tuple[float, str, str]] = {}
        self.coverage: list[tuple[float, float | None]] = []
        self.thumbs: dict[int, bytes] = {}
        self._lock = threading.Lock()

    def frame(self, index: int, t: float, status: str, reason: str = "") -> None:
        with self._lock:
            self.frames[int(index)] = (round(float(t), 4), status, reason)  # as a snapshot keeps it

    def time_of(self, index: int) -> float | None:
        """The clock time of frame ``index``, if it was answered."""
        with self._lock:
            row = self.frames.get(int(index))
        return None if row is None else row[0]

    def covered(self, t: float, coverage: dict) -> None:
        fraction = coverage.get("fraction") if coverage.get("judged", True) else None
        with self._lock:
            if not self.coverage or self.coverage[-1][1] != fraction:  # a point where the figure changed
                self.coverage.append((float(t), None if fraction is None else float(fraction)))

    def picture(self, index: int, rgb: np.ndarray) -> None:
        """Keep a small JPEG of ``rgb`` (the frame as the map used it) if ``index`` is due."""
        if not self.keep_pictures or index % self.thumb_every:
            return
        h, w = rgb.shape[:2]
        small = cv2.resize(rgb, (self.thumb_width, round(h * self.thumb_width / w)), interpolation=cv2.INTER_AREA)
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
        with self._lock:
            self.thumbs[int(index)] = jpg.tobytes()
            if len(self.thumbs) > self.max_thumbs:  # keep every other one: the whole withdrawal stays covered
                self.thumb_every *= 2
                self.thumbs = {k: v for k, v in self.thumbs.items() if k % self.thumb_every == 0}

    # -- persistence (the session's snapshot) ----------------------------------------------------
    def to_json(self) -> dict:
        with self._lock:
            rows = sorted(self.frames.items())
            return {
                "index": [i for i, _ in rows],
                "t": [round(v[0], 4) for _, v in rows],
                "status": [v[1] for _, v in rows],
                "reasons": {str(i): v[2] for i, v in rows if v[2]},
                "coverage": list(self.coverage),
                "thumb_every": self.thumb_every,
            }

    @classmethod
    def from_json(cls, value: dict, thumbs: dict[int, bytes] | None = None) -> Timeline:
        line = cls()
        reasons = value.get("reasons", {})
        for i, t, s in zip(value.get("index", []), value.get("t", []), value.get("status", []), strict=True):
            if s not in STATUSES:
                raise ValueError(f"timeline: frame {i} has status {s!r}, not one of {STATUSES}")
            line.frames[int(i)] = (float(t), s, reasons.get(str(i), ""))
        line.coverage = [(float(t), None if f is None else float(f)) for t, f in value.get("coverage", [])]
        line.thumb_every = int(value.get("thumb_every", line.thumb_every))
        line.thumbs = dict(thumbs or {})
        return line

    def pictures(self) -> dict[int, bytes]:
        """The kept thumbnails by frame index (a copy)."""
        with self._lock:
            return dict(self.thumbs)

    def write_pictures(self, folder: Path) -> None:
        """The thumbnails as ``folder/<index>.jpg``: new ones written, thinned-out ones removed."""
        folder.mkdir(parents=True, exist_ok=True)
        thumbs = self.pictures()
        for path in folder.glob("*.jpg"):
            if path.stem.isdigit() and int(path.stem) not in thumbs:
                path.unlink(missing_ok=True)
        for index, jpg in thumbs.items():
            path = folder / f"{index:06d}.jpg"
            if not path.exists():
                tmp = path.with_suffix(".tmp")
                tmp.write_bytes(jpg)
                tmp.replace(path)

    @staticmethod
    def read_pictures(folder: Path) -> dict[int, bytes]:
        if not folder.is_dir():
            return {}
        return {int(p.stem): p.read_bytes() for p in folder.glob("*.jpg") if p.stem.isdigit()}

    def rows(self) -> tuple[np.ndarray, np.ndarray, list[str], list[str], float]:
        """(indices, seconds from the first frame, statuses, reasons, the first frame's clock time)."""
        with self._lock:
            rows = sorted(self.frames.items())
        if not rows:
            return np.zeros(0, int), np.zeros(0), [], [], 0.0
        t = np.array([v[0] for _, v in rows])
        t0 = float(t.min())
        return np.array([i for i, _ in rows]), t - t0, [v[1] for _, v in rows], [v[2] for _, v in rows], t0


def spans(t: np.ndarray, statuses: list[str], reasons: list[str]) -> list[dict]:
    """Runs of lost, skipped or dropped frames (frames of a state closer than ``MERGE_S`` joined),
    each with its most common reason."""
    step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    out = []
    for state in SPAN_STATES:
        picked = [k for k, s in enumerate(statuses) if s == state]
        run: list[int] = []
        for k in picked + [None]:
            if run and (k is None or t[k] - t[run[-1]] > MERGE_S):
                why = Counter(reasons[j] for j in run if reasons[j]).most_common(1)
                reason = why[0][0] if why else UNSAID[state]
                out.append(
                    {
                        "state": state,
                        "from_s": round(float(t[run[0]]), 3),
                        "to_s": round(float(t[run[-1]]) + step, 3),
                        "frames": len(run),
                        "reason": reason,
                    }
                )
                run = []
            if k is not None:
                run.append(k)
    return sorted(out, key=lambda s: s["from_s"])


def tracked_seconds(t: np.ndarray, statuses: list[str]) -> float:
    """The time the map was being placed: each tracked frame counts until the next frame that was
    looked at (dropped and rejected frames are not: the map goes on across them), at most 1 s."""
    kept = [(ts, s) for ts, s in zip(t, statuses, strict=True) if s in ("tracked", "lost", "skipped")]
    return float(sum(min(b[0] - a[0], 1.0) for a, b in zip(kept, kept[1:]) if a[1] == "tracked"))


def speed_series(t_by_frame: dict[int, float], frames: list[int], positions_mm: np.ndarray | None, end_s: float):
    """[t_s, mm per s] per ``SPEED_BIN_S``: the camera's displacement between the first and last
    tracked frame of each bin over their time apart; None where a bin has fewer than two, or the
    map has no scale in mm."""
    bins = int(np.floor(end_s / SPEED_BIN_S)) + 1 if end_s >= 0 else 0
    out: list[list] = [[round((b + 0.5) * SPEED_BIN_S, 3), None] for b in range(bins)]
    if positions_mm is None:
        return out
    by_bin: dict[int, list[tuple[float, np.ndarray]]] = {}
    for f, p in zip(frames, positions_mm, strict=True):
        if f in t_by_frame:
            ts = t_by_frame[f]
            by_bin.setdefault(int(ts // SPEED_BIN_S), []).append((ts, p))
    for b, items in by_bin.items():
        items.sort(key=lambda x: x[0])
        (ta, pa), (tb, pb) = items[0], items[-1]
        if len(items) >= 2 and tb > ta and b < bins:
            out[b][1] = round(float(np.linalg.norm(pb - pa) / (tb - ta)), 3)
    return out


def hole_views(
    points: np.ndarray, poses: np.ndarray, K: np.ndarray, size: tuple[int, int], near: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per pose of ``poses`` (F, 4, 4): the share of the hole's points in view (in front, inside
    the image, nearer than ``near`` map units) and the size of their spread in the image (pixels).
    Only the cameras within ``near`` of a point are projected (all at once)."""
    width, height = size
    share, spread = np.zeros(len(poses)), np.zeros(len(poses))
    if not len(poses) or not len(points):
        return share, spread
    centre = points.mean(0)
    reach = near + float(np.linalg.norm(points - centre, axis=1).max())
    close = np.flatnonzero(np.linalg.norm(poses[:, :3, 3] - centre, axis=1) < reach)
    if not len(close):
        return share, spread
    R, t = poses[close, :3, :3], poses[close, :3, 3]
    uv, z = project(np.einsum("fji,fnj->fni", R, points[None] - t[:, None]), K)  # R^T (X - t), per camera
    u, v = uv[..., 0], uv[..., 1]
    inside = (z > 1e-6) & (z < near) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    share[close] = inside.mean(1)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-outside row: nan, set to 0 below
        su = np.nanmax(np.where(inside, u, np.nan), 1) - np.nanmin(np.where(inside, u, np.nan), 1)
        sv = np.nanmax(np.where(inside, v, np.nan), 1) - np.nanmin(np.where(inside, v, np.nan), 1)
    spread[close] = np.where(inside.sum(1) >= 3, np.nan_to_num(np.maximum(su, sv)), 0.0)
    return share, spread


def outline(uv: np.ndarray) -> np.ndarray:
    """The convex outline (M, 2) int of projected hole points."""
    finite = uv[np.isfinite(uv).all(1)]
    if len(finite) < 3:
        return finite.astype(np.int32)
    return cv2.convexHull(finite.astype(np.float32)).reshape(-1, 2).round().astype(np.int32)


def thumbnail(jpg: bytes, uv: np.ndarray, scale: float, label: str) -> str:
    """``data:image/jpeg;base64,...`` of a thumbnail with the hole's outline (pixels of the
    camera, ``scale`` to the thumbnail) drawn on it."""
    img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    poly = outline(uv * scale)
    colour = OUTLINE[::-1]
    if len(poly) >= 2:
        cv2.polylines(img, [poly.reshape(-1, 1, 2)], True, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.polylines(img, [poly.reshape(-1, 1, 2)], True, colour, 1, cv2.LINE_AA)
        x, y = np.clip(poly.min(0), 2, np.array(img.shape[1::-1]) - 14)
        cv2.putText(img, label, (int(x), int(y) + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 88])
    return "data:image/jpeg;base64," + base64.b64encode(enc.tobytes()).decode("ascii")


def report_holes(report: HoleReport, timeline: Timeline, frames, poses, camera: Intrinsics, mm_per_unit) -> list:
    """Each hole of ``report`` with the frames that saw it and its thumbnail (``hole_views``):
    ``first_frame``/``last_frame`` the first and last with half its points in view,
    ``best_frame`` the pictured frame with the most in view and the largest spread."""
    near = NEAR_DIAMETERS * float(report.units.get("lumen_diameter") or 0) or np.inf
    thumbs = timeline.pictures()
    K, size = camera.K, (camera.width, camera.height)
    scale = timeline.thumb_width / camera.width
    mm = lambda x: None if x is None or mm_per_unit is None else round(float(x) * mm_per_unit, 2)
    stack = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    pictured_all = np.array([f in thumbs for f in frames], bool)
    out = []
    for h in report.holes:
        points = np.asarray(h.rim or h.points, np.float64).reshape(-1, 3)
        share, spread = hole_views(points, stack, K, size, near)
        seen = np.flatnonzero(share >= 0.5)
        pictured = pictured_all.copy()
        if (pictured & (share >= 0.5)).any():  # of the pictures that see it, as first_frame and last_frame do
            pictured &= share >= 0.5
        score = np.where(pictured, share * np.minimum(spread, 0.6 * size[0]), -1.0)
        best = int(np.argmax(score)) if len(score) and score.max() > 0 else None
        if best is None and pictured.any():  # nothing pictured sees it: the pictured frame nearest the hole's own
            near_k = np.flatnonzero(pictured)
            best = int(near_k[np.argmin(np.abs(np.asarray(frames)[near_k] - h.frame))])
        entry = {
            "id": h.id,
            "area_mm2": None if h.area_cm2 is None else round(100.0 * h.area_cm2, 1),
            "clock": h.clock,
            "distance_mm": mm(h.distance),
            "length_mm": mm(h.length),
            "first_frame": int(frames[seen[0]]) if len(seen) else None,
            "last_frame": int(frames[seen[-1]]) if len(seen) else None,
            "best_frame": None,
            "thumbnail": None,
        }
        if best is not None:
            uv, _ = project(transform_points(invert_pose(poses[best]), points), K)
            entry["best_frame"] = int(frames[best])
            entry["in_view"] = round(float(share[best]), 2)
            entry["outline"] = outline(uv * scale).tolist()
            entry["thumbnail"] = thumbnail(thumbs[frames[best]], uv, scale, f"#{h.id}")
        out.append(entry)
    return out


def withdrawal_report(
    session_id: str,
    timeline: Timeline,
    report: HoleReport,
    frames: list[int],
    poses: list[np.ndarray],
    camera: Intrinsics,
    counts: dict,
    model: dict,
    speed_limit_mm_s: float,
) -> dict:
    """The report's content (the JSON of ``GET /v1/sessions/{id}/report.json``).

    ``frames``/``poses``: the trajectory (camera-to-world, map units); ``camera``: the pinhole
    camera the map was built with; ``counts``: frames by status; ``model``: ``model_summary``'s."""
    index, t, statuses, reasons, t0 = timeline.rows()
    end_s = float(t[-1]) if len(t) else 0.0
    mm_per_unit = report.units.get("mm_per_unit")
    t_by_frame = {int(i): float(s) for i, s in zip(index, t, strict=True)}
    positions = np.array([p[:3, 3] for p in poses]) * mm_per_unit if poses and mm_per_unit else None
    coverage_now = report.coverage.get("fraction") if report.coverage.get("judged", True) else None
    series = [[round(min(max(0.0, s - t0), end_s), 3), f] for s, f in timeline.coverage]
    if len(t):
        series.append([round(end_s, 3), coverage_now])  # the series ends at the session's figure
    speeds = speed_series(t_by_frame, [int(f) for f in frames], positions, end_s) if len(t) else []
    return {
        "session_id": session_id,
        "frames": {k: int(counts.get(k, 0)) for k in ("received", "processed", *STATUSES)},
        "started": t0,
        "duration_s": round(end_s, 3),
        "tracked_s": round(tracked_seconds(t, statuses), 3),
        "coverage": report.coverage,
        "coverage_series": series,
        "speed_series": speeds,
        "speed_limit_mm_s": speed_limit_mm_s,
        "fast_spans": fast_spans(speeds, speed_limit_mm_s),
        "spans": spans(t, statuses, reasons),
        "units": report.units,
        "camera": {
            "width": camera.width,
            "height": camera.height,
            "K": np.asarray(camera.K).tolist(),
            "thumbnail_width": timeline.thumb_width,
        },
        "model": model,
        "holes": report_holes(report, timeline, list(frames), list(poses), camera, mm_per_unit),
    }


def fast_spans(speeds: list[list], limit: float) -> list[dict]:
    """The stretches of the speed series over ``limit`` mm/s."""
    out: list[dict] = []
    for t, v in speeds:
        if v is not None and v > limit:
            lo, hi = t - SPEED_BIN_S / 2, t + SPEED_BIN_S / 2
            if out and abs(out[-1]["to_s"] - lo) < 1e-6:
                out[-1]["to_s"] = round(hi, 3)
                out[-1]["max_mm_s"] = max(out[-1]["max_mm_s"], v)
            else:
                out.append({"from_s": round(lo, 3), "to_s": round(hi, 3), "max_mm_s": v})
    return out


def model_summary(model) -> dict:
    """The report's ``model`` for a ``ModelFolder`` (or None: ground truth only): name and version
    from model.json, and what it was trained on."""
    meta, folder = (model.meta, model.path) if model is not None else ({}, None)
    data = meta.get("training_data") or []
    groups = Counter(str(Path(d).parent.name) or str(d) for d in data)
    return {
        "name": meta.get("name") or (Path(folder).name if folder else "unknown"),
        "version": str(meta.get("release") or meta.get("version", "unknown")),
        "precision": meta.get("precision", "fp32"),
        "trained_on": ", ".join(f"{n} sequences of {g}" for g, n in groups.items()) or "not recorded in model.json",
        "training_frames": meta.get("frames"),
    }
