"""The live budget's shedding steps, on made-up frame answers at known times."""

from fusion.budget import HOLD_S, Budget


def feed(
    budget: Budget, start: float, seconds: float, fps: float, dropped_every: int, refined: list[int], passed_every=0
) -> float:
    """Frames at ``fps`` for ``seconds``: every ``dropped_every``-th dropped, every ``passed_every``-th
    answered but passed over by the refiner (0: none)."""
    t = start
    for k in range(int(seconds * fps)):
        t = start + k / fps
        budget.note("dropped" if dropped_every and k % dropped_every == 0 else "answered", now=t)
        refined[0] += not (passed_every and k % passed_every == 0)
        budget.update(refined[0], now=t)
    return t


def test_a_short_session_sheds_the_mesher_step_by_step_and_takes_the_steps_back_when_the_cores_free_up():
    b, refined = Budget(), [0]
    t = feed(b, 0.0, 3.0, 20, 0, refined)
    assert b.level == 0 and b.mesh_interval_factor == 1.0  # every frame answered: nothing shed
    t = feed(b, t, 10.0, 20, 3, refined)  # a third dropped
    assert b.level == 2 and b.mesh_interval_factor == 6.0
    state = b.describe(now=t)
    assert abs(state["received_fps"] - 20) < 0.5 and abs(state["answered_fps"] - 13.3) < 0.5
    assert len(state["shedding"]) == 2
    assert state["summary"].startswith("mapping 20 of 20 frames a second; shedding: the mesh and holes rebuilt")
    t = feed(b, t, 3.0, 20, 0, refined)
    assert b.level == 2  # recovered, but the window still holds the drops
    t = feed(b, t, 2.0, 20, 0, refined)
    assert b.level == 1  # one step back; the next waits HOLD_S
    t = feed(b, t, HOLD_S - 2, 20, 0, refined)
    assert b.level == 1
    t = feed(b, t, 3.0, 20, 0, refined)
    assert b.level == 0 and b.describe(now=t)["shedding"] == []


def test_a_refiner_that_passes_frames_over_sheds_the_mesher_though_every_frame_is_answered():
    b, refined = Budget(), [0]
    t = feed(b, 0.0, 4.0, 20, 0, refined, passed_every=10)  # 90% mapped: within the budget
    assert b.level == 0
    t = feed(b, t, 10.0, 20, 0, refined, passed_every=3)  # a third passed over
    assert b.level == 2 and b.describe(now=t)["summary"].startswith("mapping 13 of 20 frames a second; shedding")
    t = feed(b, t, HOLD_S + 5, 20, 0, refined, passed_every=10)  # 90% again: not enough to step back
    assert b.level == 2
    t = feed(b, t, 2 * HOLD_S + 5, 20, 0, refined)  # every frame mapped: both steps back
    assert b.level == 0
