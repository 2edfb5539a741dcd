"""The control math compiled with mypyc, and the guard that keeps a stale build out.

``setup.py`` compiles :data:`NATIVE_MODULES` (the DMPC's layers, the autopilot's estimator
and inner loops) with mypyc when the package is built (``make
setup``, ``pip install``): the same sources, type-checked and turned into C extensions that sit
beside them (``qp.cpython-311-x86_64-linux-gnu.so`` next to ``qp.py`` in an editable install)
and that Python imports in their place. Nothing else changes: without a C compiler, or with
``AEROSWARM_PURE=1``, the sources run interpreted and give the same results
(``tests/unit/test_native.py`` flies both and compares). docs/performance.md has the
numbers.

A compiled module is *stale* when its source is not the one it was compiled from (an edit after
the build: the build records each source's digest, :func:`write_manifest`). mypyc compiles the
modules as one group whose calls between them are direct C calls, so a mix of compiled and
interpreted modules would run old code: when any one is stale (or missing, or
``AEROSWARM_PURE`` is set) all of them are imported from their sources, with a warning, until
the next ``make setup`` rebuilds them. :func:`install_guard` runs when ``autopilot`` is
imported, before any of them is.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

NATIVE_MODULES: tuple[str, ...] = (
    "autopilot.dmpc.qp",
    "autopilot.dmpc.geometry",
    "autopilot.dmpc.reference",
    "autopilot.dmpc.state_reference",
    "autopilot.dmpc.mpc",
    "autopilot.dmpc.planner",
    "autopilot.control.pid",
    "autopilot.control.feedback_linearization",
    "autopilot.control.guidance",
    "autopilot.control.inner_loop",
    "autopilot.control.estimator",
)
"""Modules compiled by ``setup.py``: pure math, no I/O. The DMPC's outer step, every layer,
and the autopilot's estimator and inner loops, which run at 120 Hz in every aircraft."""

GROUP = "autopilot._native"
"""mypyc group: its shared library is ``autopilot/_native__mypyc.<suffix>``."""

PURE_ENV = "AEROSWARM_PURE"
"""Set (not ``""`` or ``"0"``) at install time: do not compile; at run time: do not load."""

ROOT = Path(__file__).resolve().parent.parent
"""The directory holding the ``autopilot`` package."""

log = logging.getLogger("aeroswarm.native")


def pure_requested(env: dict[str, str] | None = None) -> bool:
    """Whether ``AEROSWARM_PURE`` asks for the interpreted modules."""
    return (os.environ if env is None else env).get(PURE_ENV, "") not in ("", "0")


def _source(root: Path, module: str) -> Path:
    return root.joinpath(*module.split(".")).with_suffix(".py")


def sources(root: Path = ROOT) -> list[Path]:
    """The ``.py`` files of :data:`NATIVE_MODULES` under ``root``."""
    return [_source(root, m) for m in NATIVE_MODULES]


def extension_of(source: Path) -> Path | None:
    """The compiled extension beside ``source`` for this interpreter, or None."""
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        ext = source.with_suffix(suffix)
        if ext.exists():
            return ext
    return None


@dataclass(frozen=True)
class NativeState:
    """What :func:`native_state` found.

    Attributes
    ----------
    compiled : tuple of str
        Modules with an up-to-date extension.
    stale : tuple of str
        Modules whose source differs from the one their extension was built from.
    missing : tuple of str
        Modules without an extension.
    """

    compiled: tuple[str, ...]
    stale: tuple[str, ...]
    missing: tuple[str, ...]

    @property
    def usable(self) -> bool:
        """Every module compiled and current: only then are the extensions loaded."""
        return not self.stale and not self.missing


def manifest_path(root: Path = ROOT, group: str = GROUP) -> Path:
    """Where the build records its sources' digests: beside the group's library."""
    pkg, _, name = group.rpartition(".")
    return root.joinpath(*pkg.split(".")) / f"{name}_build.json"


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_manifest(root: Path = ROOT, modules: Sequence[str] = NATIVE_MODULES,
                   group: str = GROUP) -> Path:
    """Record the digest of each module's source as it is compiled (``setup.py``)."""
    digests = {m: _digest(_source(root, m)) for m in modules}
    path = manifest_path(root, group)
    path.write_text(json.dumps(digests, indent=1, sort_keys=True) + "\n")
    return path


def native_state(root: Path = ROOT, modules: Sequence[str] = NATIVE_MODULES,
                 group: str = GROUP) -> NativeState:
    """Compare each module's source with the one its extension was built from.

    The build records the sources' SHA-256 (:func:`write_manifest`), and the package carries
    the record (an installed wheel too). Contents, not modification times: an install gives
    every file its own time. A module counts as missing without its extension, without the
    group's shared library (where the code is; the extension is a shim), or without a record;
    as stale when its source differs from the recorded one."""
    lib = extension_of(_source(root, f"{group}__mypyc"))
    try:
        recorded = json.loads(manifest_path(root, group).read_text())
    except (OSError, ValueError):
        recorded = {}
    compiled: list[str] = []
    stale: list[str] = []
    missing: list[str] = []
    for name in modules:
        src = _source(root, name)
        if extension_of(src) is None or lib is None or name not in recorded:
            missing.append(name)
        elif not src.exists() or _digest(src) != recorded[name]:
            stale.append(name)
        else:
            compiled.append(name)
    return NativeState(tuple(compiled), tuple(stale), tuple(missing))


class _SourceFinder:
    """Meta-path finder that imports the given modules from their ``.py`` files, passing
    over the extensions beside them."""

    def __init__(self, names: Sequence[str]) -> None:
        self.names = frozenset(names)

    def find_spec(self, fullname: str, path: Sequence[str] | None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if fullname not in self.names or not path:
            return None
        src = Path(path[0]) / (fullname.rpartition(".")[2] + ".py")
        if not src.exists():
            return None
        return importlib.util.spec_from_file_location(fullname, src)


_MODE = "pure"


def mode() -> str:
    """``"mypyc"`` when the compiled modules are in use, else ``"pure"`` (for logs and
    benchmark records)."""
    return _MODE


def install_guard() -> str:
    """Decide once, before any of :data:`NATIVE_MODULES` is imported, between the compiled
    modules and their sources; returns :func:`mode`."""
    global _MODE
    if any(isinstance(f, _SourceFinder) for f in sys.meta_path):
        return _MODE
    state = native_state()
    if state.usable and not pure_requested():
        _MODE = "mypyc"
        return _MODE
    if state.compiled or state.stale:
        # Some extensions exist but cannot all be used: none are.
        why = (f"{PURE_ENV} is set" if pure_requested()
               else f"stale: {', '.join(state.stale)}; missing: {', '.join(state.missing)}"
               " (run `make setup` to rebuild)")
        log.warning("aeroswarm: running the control math interpreted (%s)", why)
    sys.meta_path.insert(0, _SourceFinder(NATIVE_MODULES))
    _MODE = "pure"
    return _MODE
