"""Defaults of different processes that only work together in one order."""

from __future__ import annotations

from autopilot.companion import PARAMS as COMPANION
from autopilot.process import PARAMS as AUTOPILOT


def test_the_autopilot_outwaits_a_companion_that_waits_for_a_silent_neighbour():
    # A companion waits up to DMPC_NBR_WAIT_S for a silent neighbour, then plans (one step, wall
    # time well under DMPC_TAU here); were its autopilot to give up first, a healthy aircraft
    # would go to LOITER on setpoint loss (docs/reliability.md, "Waits must be ordered").
    ap, cmp_ = AUTOPILOT.defaults(), COMPANION.defaults()
    assert ap["AP_CMP_WAIT_S"] > cmp_["DMPC_NBR_WAIT_S"] + cmp_["DMPC_TAU"]
