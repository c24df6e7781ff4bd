"""The withdrawal report's parts, on made-up timelines whose answers are known."""

import base64

import cv2
import numpy as np
import pytest

from colde_core.types import Intrinsics
from fusion.holes import Hole, HoleReport
from fusion.report import Timeline, spans, speed_series, tracked_seconds, withdrawal_report
from fusion.report_page import report_page


def test_spans_join_frames_of_one_state_and_keep_their_reason():
    t = np.arange(12) / 10.0
    statuses = ["tracked", "lost", "lost", "tracked", "dropped", "tracked", "dropped", "tracked"] + ["skipped"] * 4
    reasons = ["", "photometric error 0.2", "photometric error 0.2", "", "", "", "", ""] + ["too dark"] * 4
    out = spans(t, statuses, reasons)
    assert [(s["state"], s["frames"]) for s in out] == [("lost", 2), ("dropped", 2), ("skipped", 4)]
    assert out[0]["reason"] == "photometric error 0.2" and out[0]["from_s"] == pytest.approx(0.1)
    assert out[0]["to_s"] == pytest.approx(0.3)  # the last lost frame lasts until the next one
    assert "behind" in out[1]["reason"]  # a dropped frame carries no message: the report says why
    assert out[2]["from_s"] == pytest.approx(0.8) and out[2]["to_s"] == pytest.approx(1.2)


def test_tracked_time_goes_on_across_dropped_frames_and_stops_at_a_lost_one():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 3.0])
    statuses = ["tracked", "dropped", "tracked", "lost", "lost", "tracked", "tracked"]
    # 0 -> 0.2 (across the dropped frame), 0.2 -> 0.3; then lost; 0.5 -> 3.0 capped at 1 s
    assert tracked_seconds(t, statuses) == pytest.approx(0.3 + 1.0)


def test_speed_is_the_displacement_over_each_second():
    times = {i: i / 20.0 for i in range(60)}
    frames = list(range(60))
    positions = np.array([[0.0, 0.0, 8.0 * i / 20.0] for i in frames])  # 8 mm/s along z
    series = speed_series(times, frames, positions, 59 / 20.0)
    assert [round(v, 6) for _, v in series] == [8.0, 8.0, 8.0]
    assert speed_series(times, frames, None, 59 / 20.0)[0][1] is None  # no scale: no mm


def test_timeline_thins_its_pictures_and_survives_a_snapshot(tmp_path):
    line = Timeline(thumb_every=1, thumb_width=32, max_thumbs=10)
    rgb = np.zeros((48, 64, 3), np.uint8)
    for i in range(25):
        line.frame(i, 100.0 + i / 10, "tracked" if i % 5 else "lost", "" if i % 5 else "why")
        line.picture(i, rgb)
    assert len(line.thumbs) <= 10 and line.thumbs.keys() >= {0, 16}  # every other one kept, twice over
    assert line.thumb_every == 4
    line.write_pictures(tmp_path / "pictures")
    back = Timeline.from_json(line.to_json(), Timeline.read_pictures(tmp_path / "pictures"))
    assert back.frames == line.frames and back.thumbs == line.thumbs and back.thumb_every == 4
    none = Timeline(thumb_every=1, keep_pictures=False)  # colde-serve --no-report-pictures
    none.picture(0, rgb)
    assert none.thumbs == {}
    with pytest.raises(ValueError, match="status 'flying'"):
        Timeline.from_json({"index": [0], "t": [0.0], "status": ["flying"]})


def camera_looking_down_z(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def test_a_holes_outline_is_drawn_on_the_frame_that_sees_it_and_the_page_has_every_section():
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    line = Timeline(thumb_every=1, thumb_width=64)
    frames, poses = list(range(10)), []
    for i in frames:
        line.frame(i, i / 20.0, "tracked")
        line.picture(i, np.full((48, 64, 3), 90, np.uint8))
        poses.append(camera_looking_down_z(-0.5 * i))  # withdrawing: the wall ahead grows further
        line.covered(i / 20.0, {"fraction": i / 20.0})
    ring = [[0.4 * np.cos(a), 0.4 * np.sin(a), 1.0] for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
    hole = Hole(1, [0, 0, 1.0], 0.5, 0.1, 3, 1.0, 0.2, 40.0, 0, 0, points=ring, rim=ring, area_cm2=0.5)
    report = HoleReport(
        [hole], {"fraction": 0.45, "judged": True}, 9, units={"mm_per_unit": 10.0, "lumen_diameter": 3.0}
    )
    counts = {"received": 10, "processed": 10, "tracked": 10}
    content = withdrawal_report(
        "s1",
        line,
        report,
        frames,
        poses,
        Intrinsics(64, 48, K),
        counts,
        {"name": "m", "version": "1", "precision": "fp32", "trained_on": "x"},
        15.0,
    )
    (h,) = content["holes"]
    # frame 0 sees the ring 1 unit ahead, widest; beyond 3 units (one lumen diameter) it is out of view
    assert (h["best_frame"], h["first_frame"], h["last_frame"]) == (0, 0, 3)
    assert h["area_mm2"] == 50.0 and h["distance_mm"] == 10.0  # 1 unit of 10 mm
    img = cv2.imdecode(np.frombuffer(base64.b64decode(h["thumbnail"].split(",")[1]), np.uint8), cv2.IMREAD_COLOR)
    (x0, y0), (x1, y1) = np.min(h["outline"], 0), np.max(h["outline"], 0)
    assert (x0, y0, x1, y1) == pytest.approx((12, 4, 52, 44), abs=2)  # 0.4 at distance 1: 20 px around the centre
    assert img[y0, (x0 + x1) // 2].astype(int).sum() > img[24, 32].astype(int).sum() + 60  # drawn, not the grey
    assert content["coverage_series"][-1] == [0.45, 0.45]  # ends at the session's figure
    assert [v for _, v in content["speed_series"]][0] == pytest.approx(100.0)  # 0.5 units x 10 mm per frame at 20 fps
    assert content["fast_spans"] == [{"from_s": 0.0, "to_s": 1.0, "max_mm_s": 100.0}]
    page = report_page(content, np.zeros((20, 30, 3), np.uint8))
    for section in ("summary", "coverage", "speed", "holes", "map", "spans", "model", "trust"):
        assert f'id="{section}"' in page
    assert "http://" not in page and "https://" not in page  # nothing fetched from elsewhere
