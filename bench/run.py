"""`make bench`: run every benchmark, write bench/results/*.json and docs/performance.md.

Each suite is a module ``bench/bench_*.py`` with ``run(quick) -> dict``. The previous results file
of a suite is kept as ``*.prev.json`` so docs/performance.md shows old and new side by side.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import autopilot  # noqa: F401 - before numpy: one BLAS thread (autopilot/__init__.py)

HERE = Path(__file__).parent
RESULTS = HERE / "results"
SUITES = ["world", "dmpc", "stack", "links", "wire"]


_ECHO = ("import os\nwhile True:\n    b = os.read(0, 1)\n    if not b:\n        break\n"
         "    os.write(1, b)\n")


def speed() -> dict[str, float]:
    """How fast this machine is at what the stack does most, code-independent: the same three
    figures on another machine (or in a busier hour) say how far the suite's own figures may be
    compared. Best of 5 each (the least disturbed), ~1 s in all.

    - ``python_ms``: a fixed pure-Python loop (float arithmetic, calls, a tuple, a dict).
    - ``numpy_us``: one small-array step as the DMPC takes thousands of (a 2-vector made, a 2x2
      product, a sum back to a float).
    - ``pingpong_us``: one byte to a child process over a pipe and back, wall time: two
      wake-ups of a sleeping process, the price every lockstep exchange of the stack pays.
    """
    import numpy as np

    def py_loop() -> None:
        d: dict[int, float] = {}
        s = 0.0
        for i in range(200_000):
            s += math.hypot(i * 0.5, 3.0)
            d[i & 255] = s
            _ = (s, i)
        del d

    m2 = np.array([[1.0, 0.5], [0.25, 2.0]])

    def np_steps(n: int = 5_000) -> None:
        for i in range(n):
            float((m2 @ np.array([i * 0.5, 1.0])).sum())

    def best(fn: Any, reps: int = 5) -> float:
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return min(ts)

    out = {"python_ms": best(py_loop) * 1e3, "numpy_us": best(np_steps) / 5_000 * 1e6}
    child = subprocess.Popen([sys.executable, "-c", _ECHO], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, bufsize=0)
    try:
        assert child.stdin is not None and child.stdout is not None
        wi, ro = child.stdin.fileno(), child.stdout.fileno()

        def pingpong(n: int = 500) -> None:
            for _ in range(n):
                os.write(wi, b"x")
                os.read(ro, 1)

        pingpong(50)  # the child's start-up
        out["pingpong_us"] = best(pingpong) / 500 * 1e6
    finally:
        child.stdin.close()  # type: ignore[union-attr]
        child.wait(10)
    return {k: round(v, 2) for k, v in out.items()}


def machine() -> dict[str, Any]:
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                 text=True, cwd=HERE.parent).stdout.strip(),
        # The version decides a Zenoh session's idle CPU by a factor of 6 (docs/zenoh.md).
        "zenoh": importlib.metadata.version("eclipse-zenoh"),
        "speed": speed(),
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="shorter runs (a smoke test)")
    ap.add_argument("suites", nargs="*", default=SUITES)
    args = ap.parse_args()
    RESULTS.mkdir(exist_ok=True)
    sys.path.insert(0, str(HERE))
    for name in args.suites:
        path = HERE / f"bench_{name}.py"
        if not path.exists():
            print(f"bench: no suite {name} yet, skipped")
            continue
        mod = importlib.import_module(f"bench_{name}")
        print(f"bench: {name} ...", flush=True)
        result = {"machine": machine(), "quick": args.quick, "result": mod.run(args.quick)}
        out = RESULTS / f"{name}.json"
        if out.exists():
            shutil.copy(out, RESULTS / f"{name}.prev.json")
        out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"bench: wrote {out}")
    import report

    (HERE.parent / "docs" / "performance.md").write_text(report.render(RESULTS))
    print("bench: wrote docs/performance.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
