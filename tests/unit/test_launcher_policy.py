"""`aeroswarm run` flying as fast as it can puts its processes under SCHED_BATCH (real child
processes, the kernel's own policy read back); paced against the wall clock, it does not."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from gcs.launcher import Launcher, batch_policy

ROOT = Path(__file__).parents[2]

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux only")


@pytest.mark.parametrize(("speed", "policy"), [(0.0, "SCHED_BATCH"), (1.0, "SCHED_OTHER")])
def test_a_run_as_fast_as_it_can_goes_batch(tmp_path: Path, speed: float, policy: str) -> None:
    la = Launcher(str(ROOT / "scenarios" / "short.toml"), tmp_path, speed=speed, progress=False)
    child = la._start("sleeper", [sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert os.sched_getscheduler(child.popen.pid) == getattr(os, policy)
    finally:
        child.popen.kill()
        child.popen.wait()


def test_a_process_that_is_gone_is_refused_quietly() -> None:
    import subprocess

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    assert batch_policy(p.pid) is False
