"""A session's workers cannot die: a fault inside them becomes a frame's answer and an error
message, the loop starts again, and the next frames are processed (in-process, real model)."""

import asyncio
import threading
import time

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from colde_core.imageheader import HeaderError, read_header
from colde_core.inference import ModelFolder
from fusion.config import ReconConfig
from server.frames import decode_frame
from server.metrics import Metrics
from server.session import Session
from server.settings import Settings


@pytest.fixture(scope="module")
def session(tiny_model):
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    model = ModelFolder(tiny_model)
    cfg = ReconConfig()
    cfg.volume.preallocate = False
    s = Session("t", _camera(model), model, cfg, Settings(model=str(tiny_model)), Metrics(), loop, None)
    yield s
    s.close()
    loop.call_soon_threadsafe(loop.stop)


def _camera(model):
    from colde_core.types import Intrinsics

    return Intrinsics.from_fov(model.width, model.height, 110.0)


def _frame(seed: int) -> bytes:
    img = cv2.resize(np.random.default_rng(seed).integers(40, 220, (8, 12, 3), dtype=np.uint8), (96, 64))
    return cv2.imencode(".jpg", img)[1].tobytes()


def _answers(s: Session, count: int, timeout=60) -> list[dict]:
    deadline = time.time() + timeout
    while sum(m["type"] == "frame" for m in s.outbox.messages) < count and time.time() < deadline:
        time.sleep(0.05)
    return list(s.outbox.messages)


def test_a_worker_killed_on_purpose_is_restarted_and_the_session_goes_on(session, monkeypatch):
    original = session.recon.prepare
    calls = {"n": 0}

    def dies_once(frame, light=False):
        calls["n"] += 1
        if calls["n"] == 1:
            raise SystemError("killed on purpose")  # inside one frame's handling: that frame's answer
        return original(frame, light)

    # a fault outside the per-frame handler: the loop itself raises once
    real_snapshot = session._maybe_snapshot
    state = {"armed": True}

    def loop_fault():
        if state["armed"]:
            state["armed"] = False
            raise RuntimeError("the loop died")
        real_snapshot()

    monkeypatch.setattr(session, "_maybe_snapshot", loop_fault)
    monkeypatch.setattr(session.recon, "prepare", dies_once)
    session.outbox.messages.clear()
    for i in range(3):
        session.submit(_frame(i))
        time.sleep(0.3)
    messages = _answers(session, 3)
    frames = [m for m in messages if m["type"] == "frame"]
    assert [m["index"] for m in frames] == [0, 1, 2]
    assert frames[0]["status"] == "rejected" and "killed on purpose" in frames[0]["error"]
    assert all(m["status"] in ("tracked", "lost") for m in frames[1:])
    errors = [m for m in messages if m["type"] == "error"]
    assert any("restarted" in m["error"] for m in errors)
    assert session.worker_restarts >= 1 and session.metrics.worker_restarts >= 1 and session.metrics.frame_errors >= 1
    assert session.pipeline.alive and session.pipeline.restarts >= 1
    assert "colde_worker_restarts_total 1" in session.metrics.render()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000))
def test_random_bytes_never_raise_anything_but_a_header_error(data):
    try:
        h = read_header(data)
    except HeaderError:
        return
    assert h.width > 0 and h.height > 0


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(st.data())
def test_mutated_images_are_decoded_or_refused_never_raised(session, data):
    good = (
        _frame(7)
        if data.draw(st.booleans())
        else cv2.imencode(".png", np.full((64, 96, 3), 120, np.uint8))[1].tobytes()
    )
    b = bytearray(good)
    for _ in range(data.draw(st.integers(1, 8))):
        b[data.draw(st.integers(0, len(b) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(b)))
    rgb, refusal, _ = decode_frame(bytes(b[:cut]), session.camera)
    assert (rgb is None) == bool(refusal)
    if rgb is not None:
        assert rgb.shape == (64, 96, 3) and rgb.dtype == np.uint8


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=20,
)
camera_like = st.fixed_dictionaries(
    {},
    optional={
        "width": json_values | st.integers(0, 5000),
        "height": json_values | st.integers(0, 5000),
        "K": json_values
        | st.lists(st.lists(st.floats(-1e4, 1e4) | json_values, min_size=3, max_size=3), min_size=3, max_size=3),
        "distortion": json_values,
        "mask": json_values,
    },
)


@settings(max_examples=400, deadline=None)
@given(st.one_of(json_values, camera_like))
def test_random_camera_bodies_give_a_camera_or_a_value_error(body):
    from colde_core.camera import camera_from_json

    try:
        cam = camera_from_json(body)
    except ValueError as e:
        assert str(e).startswith("camera")
        return
    assert 16 <= cam.width <= 4096 and 16 <= cam.height <= 4096 and np.isfinite(cam.K).all()


@settings(max_examples=400, deadline=None)
@given(st.one_of(st.text(max_size=300), json_values.map(lambda v: __import__("json").dumps(v))))
def test_random_text_messages_are_refused_with_a_reason_or_are_end(text):
    from server.app import text_message_error

    why = text_message_error(text, 4096)
    assert isinstance(why, str)
    if not why:
        assert __import__("json").loads(text)["type"] == "end"
