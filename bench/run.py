"""`make bench`: run every benchmark, write bench/results/*.json and docs/performance.md.

Each suite is a module ``bench/bench_*.py`` with ``run(quick) -> dict``. The previous results file
of a suite is kept as ``*.prev.json`` so docs/performance.md shows old and new side by side.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import autopilot  # noqa: F401 - before numpy: one BLAS thread (autopilot/__init__.py)

HERE = Path(__file__).parent
RESULTS = HERE / "results"
SUITES = ["world", "dmpc", "stack", "links", "wire"]


def machine() -> dict[str, str]:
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
