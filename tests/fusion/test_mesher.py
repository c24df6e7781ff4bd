"""The mesher's process: how it is started."""

import os

import pytest

from fusion.config import ReconConfig
from fusion.mesher import Mesher


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="process priorities are POSIX")
def test_the_mesher_process_runs_below_the_frame_path_from_its_start_not_after_its_imports():
    """A spawned child imports its modules before its own code runs; the parent lowers its priority
    as soon as it is started, so that those imports do not take the cores from a session's first
    frames. Read right after the start, while the child is still importing."""
    cfg = ReconConfig()
    mesher = Mesher(cfg, True, None)
    try:
        child = os.getpriority(os.PRIO_PROCESS, mesher._proc.pid)
        assert child == min(19, os.getpriority(os.PRIO_PROCESS, 0) + cfg.holes.mesher_nice)
    finally:
        mesher.close()
