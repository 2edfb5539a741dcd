"""Build hook: compile the control math with mypyc (autopilot/_native.NATIVE_MODULES).

Everything else is in pyproject.toml. Without a C compiler, or with ``AEROSWARM_PURE=1`` set,
the build goes on without the extensions and the same sources run interpreted.
"""

import sys
from pathlib import Path

from setuptools import setup

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autopilot._native import (  # noqa: E402
    GROUP,
    ROOT,
    pure_requested,
    sources,
    write_manifest,
)


def native_extensions() -> list:
    if pure_requested():
        return []
    try:
        from mypyc.build import mypycify

        paths = [str(p.relative_to(ROOT)) for p in sources()]
        write_manifest()  # what is compiled, so that an edit afterwards is seen (_native.py)
        exts = mypycify(["--ignore-missing-imports", *paths], opt_level="3", group_name=GROUP)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - mypy's errors exit
        print(f"aeroswarm: not compiling the control math ({exc!r}): it runs interpreted",
              file=sys.stderr)
        return []
    for ext in exts:
        ext.optional = True  # a failed C compile (no compiler) warns and installs the sources
    return exts


setup(ext_modules=native_extensions())
