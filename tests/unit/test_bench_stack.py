"""The stack benchmark's account of neighbours in range (bench/bench_stack.py)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import bench_stack  # noqa: E402

from autopilot.scenario import loads  # noqa: E402


def test_every_aircraft_of_the_small_line_abreast_is_in_range_of_every_other() -> None:
    # Five aircraft 150 m apart on a line abreast: the widest pair is 600 m apart, well inside
    # the 3 km cut-off, so each has the other four in range.
    assert bench_stack.neighbours_in_cutoff(5) == 4.0
    assert bench_stack.neighbours_in_cutoff(1) == 0.0


def test_the_generated_hundred_is_wider_than_the_cut_off() -> None:
    starts = [u.position_ne_m for u in loads(bench_stack.flown_scenario(100, 20.0)).uavs]
    widest = max(math.dist(a, b) for a in starts for b in starts)
    assert widest > 3000.0
    near = bench_stack.neighbours_in_cutoff(100)
    assert 4.0 < near < 99.0
