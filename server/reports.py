"""A session's withdrawal report (``GET /v1/sessions/{id}/report`` and ``report.json``): the
session's timeline, latest hole report and trajectory through ``fusion.report``, the page
through ``fusion.report_page``. Built on a worker thread, never on the event loop."""

from __future__ import annotations

from fusion.picture import picture
from fusion.report import withdrawal_report
from fusion.report_page import report_page

MAX_SPEED_LIMIT = 1000.0


def check_speed_limit(value: float | None, default: float) -> float:
    """The report's speed limit in mm/s: ``value`` if given, else the server's setting."""
    limit = default if value is None else value
    if not (0.0 < limit <= MAX_SPEED_LIMIT):
        raise ValueError(f"speed_limit must be above 0 and at most {MAX_SPEED_LIMIT:g} mm/s, got {limit:g}")
    return float(limit)


def session_report(session, speed_limit_mm_s: float, page: bool = False) -> dict | str:
    """The report so far of ``session`` (a ``server.session.Session``): its content, or with
    ``page`` the self-contained HTML page with the map's picture. The mesh, holes and
    trajectory are read once, so that the page's picture is of the map the content describes."""
    update = session.recon.latest
    frames, poses = session.recon.trajectory()
    counts = dict(session.counts)  # a copy in one step: the workers only add to it
    content = withdrawal_report(
        session.id,
        session.timeline,
        update.report,
        frames,
        poses,
        session.recon.camera.intrinsics,
        counts,
        session.model_info,
        speed_limit_mm_s,
    )
    if not page:
        return content
    image = picture(update.vertices, update.triangles, update.colors, poses, update.report, f"session {session.id}")
    return report_page(content, image)
