"""fusion.pipeline: order, newest-wins backpressure, drain, and workers that cannot die."""

import threading
import time

import pytest

from fusion.pipeline import FramePipeline


def test_frames_are_fused_in_order_and_the_oldest_waiting_is_dropped():
    fused, dropped, gate = [], [], threading.Event()

    def prepare(item):
        gate.wait(5)  # hold the first frame so the queue fills
        return item.index

    p = FramePipeline(prepare, lambda item, x: fused.append(x), lambda item: dropped.append(item.index), queue_frames=2)
    for i in range(6):
        p.submit(i, b"")
        time.sleep(0.02)
    gate.set()
    assert p.drain(10)
    p.close()
    # frame 0 was being prepared; of 1..5 only the newest two waited: 1, 2, 3 were dropped
    assert dropped == [1, 2, 3] and fused == [0, 4, 5]


def test_while_held_no_frame_is_prepared_and_the_newest_goes_next():
    prepared, dropped, behind = [], [], threading.Event()
    behind.set()
    p = FramePipeline(
        lambda item: prepared.append(item.index) or item.index,
        lambda item, x: None,
        lambda item: dropped.append(item.index),
        queue_frames=2,
        hold=lambda in_flight: behind.is_set(),
    )
    for i in range(5):
        p.submit(i, b"")
        time.sleep(0.02)
    held = list(prepared)
    behind.clear()
    assert p.drain(10)
    p.close()
    # nothing was taken while held; the queue kept the newest two, the older three were dropped
    assert held == [] and dropped == [0, 1, 2] and prepared == [3, 4]


def held_pipeline(queue_frames: int):
    """A pipeline held (``behind`` set) with a light path: it, and what went full, light, dropped."""
    full, light, dropped, behind = [], [], [], threading.Event()
    behind.set()
    p = FramePipeline(
        lambda item: full.append(item.index) or item.index,
        lambda item, x: None,
        lambda item: dropped.append(item.index),
        queue_frames=queue_frames,
        hold=lambda in_flight: behind.is_set(),
        prepare_light=lambda item: light.append(item.index) or item.index,
    )
    return p, full, light, dropped, behind


def test_while_held_frames_are_prepared_light_and_none_is_dropped():
    p, full, light, dropped, behind = held_pipeline(queue_frames=2)
    for i in range(5):
        p.submit(i, b"")
        time.sleep(0.02)
    behind.clear()
    for i in range(5, 8):
        p.submit(i, b"")
        time.sleep(0.02)
    assert p.drain(10)
    p.close()
    # held: every frame answered from the light path; let go: in full again
    assert light == [0, 1, 2, 3, 4] and full == [5, 6, 7] and dropped == [] and p.light == 5


def test_a_frame_asked_light_that_comes_with_depth_counts_in_full():
    """``prepare_light`` may still prepare a frame in full (the service: while the last frame with
    depth was not answered tracked); its result's ``light`` says so, and it counts in full: in
    ``light`` and in the frames in flight that ``hold`` reads."""
    from types import SimpleNamespace

    gate, seen = threading.Event(), []

    def light(item):
        gate.wait(5)
        return SimpleNamespace(light=item.index != 0)  # frame 0 came with depth after all

    p = FramePipeline(
        lambda item: SimpleNamespace(light=False),
        lambda item, x: time.sleep(0.2),  # frame 0 stays in flight while frame 1 is considered
        lambda item: None,
        hold=lambda in_flight: seen.append(in_flight) or True,
        prepare_light=light,
    )
    p.submit(0, b"")
    time.sleep(0.05)
    p.submit(1, b"")
    gate.set()
    assert p.drain(10)
    p.close()
    assert p.light == 1 and 1 in seen  # frame 1 alone counted light; frame 0 was in flight in full


def test_a_long_queue_waits_in_full_instead_of_going_light():
    p, full, light, dropped, behind = held_pipeline(queue_frames=8)
    for i in range(10):
        p.submit(i, b"")
        time.sleep(0.02)
    behind.clear()
    assert p.drain(10)
    p.close()
    # held, frames wait until the queue is within a frame of full (7): then the oldest goes light
    assert light == [0, 1, 2, 3] and full == list(range(4, 10)) and dropped == []


@pytest.mark.parametrize("mapping", [True, False])
def test_a_backlog_goes_light_only_while_the_later_stage_has_a_frame_with_depth(mapping):
    """A frame with another waiting behind it is prepared light (1 had 2 behind it; 2 had nothing
    behind it); with ``mapping(in_flight)`` false (the refiner holds no frame with depth and none
    is coming) it is prepared in full all the same, so that on a CPU whose PoseNet
    alone barely keeps up the map is never left without frames (those behind wait or are dropped)."""
    full, light, dropped, gate = [], [], [], threading.Event()

    def prepare(item):
        gate.wait(5)  # the first frame is slow: two more arrive meanwhile
        full.append(item.index)
        return item.index

    p = FramePipeline(
        prepare,
        lambda item, x: None,
        lambda item: dropped.append(item.index),
        prepare_light=lambda item: light.append(item.index) or 1,
        mapping=lambda in_flight: mapping,
    )
    for i in range(3):
        p.submit(i, b"")
        time.sleep(0.02)
    gate.set()
    assert p.drain(10)
    p.close()
    assert (full, light, dropped) == (([0, 2], [1], []) if mapping else ([0, 1, 2], [], []))


def test_block_waits_instead_of_dropping():
    fused, dropped = [], []
    p = FramePipeline(
        lambda item: (time.sleep(0.01), item.index)[1],
        lambda item, x: fused.append(x),
        lambda item: dropped.append(item.index),
    )
    for i in range(20):
        p.submit(i, b"", block=True)
    assert p.drain(10)
    p.close()
    assert fused == list(range(20)) and dropped == []


def test_a_worker_that_raises_is_restarted_and_told_which_frame_it_held():
    errors, fused = [], []

    def fuse(item, x):
        if item.index == 2:
            raise RuntimeError("boom")
        fused.append(x)

    p = FramePipeline(
        lambda item: item.index,
        fuse,
        lambda item: None,
        on_error=lambda stage, item, e: errors.append((stage, item.index, str(e))),
    )
    for i in range(5):
        p.submit(i, b"", block=True)
    assert p.drain(10)
    assert p.alive and p.restarts == 1
    p.close()
    assert errors == [("fuse", 2, "boom")] and fused == [0, 1, 3, 4]


@pytest.mark.parametrize("with_light, mapping", [(True, True), (True, False), (False, True)])
def test_the_queue_stretches_to_the_frames_that_arrive_during_a_full_prepare(with_light, mapping):
    """A full prepare takes five frame intervals: with a light path the queue stretches to hold the
    frames that arrive meanwhile, and a backlog goes light where one more full prepare would make it
    overflow, even with the later stage waiting for a frame with depth (``mapping`` False): after
    the first full prepare is timed, nothing more is dropped. Without a light path the queue stays
    at ``queue_frames``."""
    from types import SimpleNamespace

    dropped, full = [], []
    p = FramePipeline(
        lambda item: full.append(item.index) or time.sleep(0.2) or SimpleNamespace(depth=1, light=False),
        lambda item, x: None,
        lambda item: dropped.append(item.index),
        queue_frames=2,
        prepare_light=(lambda item: SimpleNamespace(depth=None, light=True)) if with_light else None,
        mapping=lambda in_flight: mapping,
    )
    for i in range(30):
        p.submit(i, b"")
        time.sleep(0.04)
    assert p.drain(10)
    p.close()
    if with_light:
        assert 4 <= p.limit <= 8 and p.light >= 15 and len(full) >= 3  # 0.2 s over 0.04 s, plus one
        # only while the first full prepare was being timed, and at most one more where a busy CPU
        # stretches a prepare past its measured time (without the overflow rule, the line above fails)
        assert sum(i >= 8 for i in dropped) <= 1, dropped
    else:
        assert p.limit == 2 and len(dropped) >= 15
