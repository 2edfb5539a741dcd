"""The DMPC's mypyc-compiled modules (autopilot/_native.py): the same flight as the sources, a
stale build never loaded, and a build that happened wherever a C compiler exists."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from autopilot import _native

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
SUFFIX = __import__("importlib.machinery").machinery.EXTENSION_SUFFIXES[0]


def fly(steps: int) -> dict[str, Any]:
    """Five planners past the paper's obstacles on the nominal model (the DMPC bench's flight):
    every step's acceleration, waypoint status and active rows, and which build ran."""
    import numpy as np

    import autopilot.dmpc.planner as planner_mod
    from autopilot.dmpc.planner import DmpcPlanner
    from autopilot.dmpc.reference import paper_formation
    from autopilot.msg.dmpc import Obstacle

    starts = [np.array([-250.0 * (k // 2), 30.0, 250.0 * (k % 2) - 250.0, 0.0])
              for k in range(5)]
    obstacles = [Obstacle(0, (2600.0, 250.0), 500.0), Obstacle(1, (5200.0, -350.0), 500.0)]
    planners = [DmpcPlanner(k, {}, s, clock=lambda: 0.0) for k, s in enumerate(starts)]
    A, B = planners[0].mpc.model.A, planners[0].mpc.model.B
    xs = [s.copy() for s in starts]
    plans: dict[int, object] = {}
    out_steps = []
    for t in range(steps):
        new = {}
        for k, p in enumerate(planners):
            out = p.step(float(t), xs[k], goal_ne_m=(8000.0, 0.0) if k == 0 else None,
                         neighbours=[pl for j, pl in plans.items() if j != k],
                         obstacles=obstacles, formation=paper_formation())
            new[k] = out.plan
            out_steps.append([list(map(float, out.accel_ne_m_s2)), out.waypoint.status.name,
                              list(out.waypoint.active)])
            xs[k] = A @ xs[k] + B @ np.asarray(out.accel_ne_m_s2)
        plans = new
    return {"file": planner_mod.__file__, "mode": _native.mode(), "steps": out_steps}


def fly_autopilot(seconds: float) -> dict[str, Any]:
    """One aircraft of the in-process SITL (real JSBSim, HIL bytes) in LOITER: the estimate
    and the actuator commands every second, and which build ran the control modules."""
    sys.path.insert(0, str(REPO))
    import autopilot.control.estimator as est_mod
    from sim.airframe import InitialCondition
    from tests.sitl.inproc import LOITER, InProcSitl

    s = InProcSitl([InitialCondition((0.0, 0.0, -300.0), 0.0, 30.0)])
    s.arm(0)
    s.set_mode(0, LOITER)
    out = []
    try:
        for _ in range(int(seconds)):
            s.run(1.0)
            e = s.est(0)
            out.append([*map(float, e.position_ned_m), *map(float, e.velocity_ned_m_s),
                        *map(float, e.attitude_q)])
    finally:
        s.close()
    return {"file": est_mod.__file__, "mode": _native.mode(), "steps": out}


def _run_in_subprocess(call: str, pure: bool) -> dict[str, Any]:
    env = dict(os.environ)
    env.pop(_native.PURE_ENV, None)
    if pure:
        env[_native.PURE_ENV] = "1"
    code = (f"import sys, json; sys.path.insert(0, {str(HERE)!r}); import test_native; "
            f"print(json.dumps(test_native.{call}))")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def _both_builds(call: str, n: int) -> tuple[list[Any], list[Any]]:
    """``call``'s steps interpreted and compiled (each run really used that build)."""
    if not _native.native_state().usable:
        pytest.skip("no current compiled build to compare (no C compiler, or stale)")
    pure = _run_in_subprocess(call, pure=True)
    native = _run_in_subprocess(call, pure=False)
    assert pure["mode"] == "pure" and str(pure["file"]).endswith(".py")
    assert native["mode"] == "mypyc" and str(native["file"]).endswith(SUFFIX)
    assert len(pure["steps"]) == len(native["steps"]) == n
    return pure["steps"], native["steps"]


def test_interpreted_and_compiled_modules_fly_the_same() -> None:
    pure, native = _both_builds("fly(60)", 300)
    statuses = set()
    for (a_p, st_p, act_p), (a_n, st_n, act_n) in zip(pure, native, strict=True):
        assert st_p == st_n and act_p == act_n
        assert a_p == pytest.approx(a_n, rel=1e-9, abs=1e-9)
        statuses.add(st_p)
    # The flight reaches the obstacles: more than the unconstrained stage is compared.
    assert len(statuses) >= 2


def test_interpreted_and_compiled_control_modules_fly_the_same() -> None:
    pure, native = _both_builds("fly_autopilot(20)", 20)
    for a, b in zip(pure, native, strict=True):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-9)
    # It flew: the loiter has moved the aircraft away from its start.
    north, east = pure[-1][0], pure[-1][1]
    assert math.hypot(north, east) > 100.0


def test_pure_env_imports_every_native_module_from_its_source() -> None:
    env = dict(os.environ, **{_native.PURE_ENV: "1"})
    code = ("import importlib, autopilot._native as n; "
            "print(n.mode(), *(importlib.import_module(m).__file__ for m in n.NATIVE_MODULES))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=60, check=True).stdout.split()
    assert out[0] == "pure"
    assert len(out) == 1 + len(_native.NATIVE_MODULES)
    assert all(f.endswith(".py") for f in out[1:])


def test_native_state_tells_current_stale_and_missing_extensions(tmp_path: Path) -> None:
    """By the sources' digests recorded at the build, not by file times (an installed wheel
    gives every file its own)."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    names = ("pkg.fresh", "pkg.edited", "pkg.plain")
    for name in ("fresh", "edited", "plain"):
        (pkg / f"{name}.py").write_text(f"x = {name!r}\n")
    for name in ("fresh", "edited"):
        (pkg / f"{name}{SUFFIX}").write_bytes(b"")  # the shims
    lib = pkg / f"grp__mypyc{SUFFIX}"  # the group's library: the code
    lib.write_bytes(b"")
    manifest = _native.write_manifest(tmp_path, names, group="pkg.grp")
    assert manifest == pkg / "grp_build.json"
    (pkg / "edited.py").write_text("x = 'edited after the build'\n")
    os.utime(pkg / "fresh.py", (time.time() + 100.0,) * 2)  # touched, not changed
    state = _native.native_state(tmp_path, names, group="pkg.grp")
    assert state.compiled == ("pkg.fresh",)
    assert state.stale == ("pkg.edited",)
    assert state.missing == ("pkg.plain",)
    assert not state.usable
    assert _native.native_state(tmp_path, ("pkg.fresh",), group="pkg.grp").usable
    lib.unlink()  # shims without their library cannot load
    assert _native.native_state(tmp_path, ("pkg.fresh",), group="pkg.grp").missing == (
        "pkg.fresh",)
    lib.write_bytes(b"")
    manifest.unlink()  # nothing says what was compiled
    assert _native.native_state(tmp_path, ("pkg.fresh",), group="pkg.grp").missing == (
        "pkg.fresh",)


def test_a_stale_build_is_not_loaded(tmp_path: Path) -> None:
    """A copy of the package whose one source is newer than its extension imports every
    native module from its source, and says why."""
    state = _native.native_state()
    if not state.usable:
        pytest.skip("no compiled build to copy")
    copy = tmp_path / "autopilot"
    shutil.copytree(REPO / "autopilot", copy, ignore=shutil.ignore_patterns("__pycache__"))
    edited = copy / "dmpc" / "mpc.py"
    assert _native.extension_of(edited) is not None
    edited.write_text(edited.read_text() + "\n# edited after the build\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    env.pop(_native.PURE_ENV, None)
    code = ("import autopilot, autopilot._native as n, autopilot.dmpc.qp as q; "
            "print(n.mode(), autopilot.__file__, q.__file__)")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60, check=True, cwd=tmp_path)
    mode, pkg_file, qp_file = run.stdout.split()
    assert pkg_file.startswith(str(tmp_path))
    assert mode == "pure" and qp_file.endswith("qp.py")  # qp itself is current
    assert "stale: autopilot.dmpc.mpc" in run.stderr and "make setup" in run.stderr


def test_the_modules_are_compiled_where_a_c_compiler_exists() -> None:
    """`make setup` compiles them; without a compiler the sources run (and this is skipped)."""
    if _native.pure_requested():
        pytest.skip(f"{_native.PURE_ENV} is set")
    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler: the DMPC modules run interpreted")
    state = _native.native_state()
    assert state.usable, f"not compiled: {state} (run `make setup`)"
    assert _native.mode() == "mypyc"
