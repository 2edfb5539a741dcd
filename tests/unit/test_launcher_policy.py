"""`aeroswarm run --batch` puts its processes under SCHED_BATCH (real child processes, the
kernel's own policy read back); without it they keep the default policy."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from gcs.launcher import Launcher, batch_policy

ROOT = Path(__file__).parents[2]

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux only")


@pytest.mark.parametrize(("batch", "policy"), [(True, "SCHED_BATCH"), (False, "SCHED_OTHER")])
def test_a_batch_run_starts_its_processes_batch(tmp_path: Path, batch: bool, policy: str) -> None:
    la = Launcher(str(ROOT / "scenarios" / "short.toml"), tmp_path, batch=batch, progress=False)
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
