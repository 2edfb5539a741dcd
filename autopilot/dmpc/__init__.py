"""Layers 2 and 3 of the DMPC (Ariola et al. 2016, sec. 4): state/input reference, tube MPC.

Pure math: arrays in, arrays out, the period passed in. See docs/dmpc.md.
"""

from autopilot.dmpc.model import NominalModel, dlqr, double_integrator
from autopilot.dmpc.mpc import (
    ALL_PARAMS as PARAMS,
)
from autopilot.dmpc.mpc import (
    DMPCConfig,
    KeepOut,
    MPCResult,
    TubeMPC,
    condensed_hessians,
)
from autopilot.dmpc.qp import (
    SOLVER_NAMES,
    DaqpSolver,
    ProxsuiteSolver,
    QPProblem,
    QPResult,
    QPSolver,
    QpsolversSolver,
    SolveStatus,
    make_solver,
)
from autopilot.dmpc.state_reference import (
    ReferenceConfig,
    ReferenceGain,
    ReferenceState,
    ReferenceWindow,
    StateReference,
    reference_gain,
    reference_window,
)
from autopilot.dmpc.tube import (
    RPISet,
    Tube,
    TubeConfig,
    design_tube,
    facet_directions,
    rpi_outer_approximation,
    terminal_weight,
)

__all__ = [
    "PARAMS", "SOLVER_NAMES", "DMPCConfig", "DaqpSolver", "KeepOut", "MPCResult", "NominalModel",
    "ProxsuiteSolver", "QPProblem", "QPResult", "QPSolver", "QpsolversSolver", "RPISet",
    "ReferenceConfig", "ReferenceGain", "ReferenceState", "ReferenceWindow", "SolveStatus",
    "StateReference", "Tube", "TubeConfig", "TubeMPC", "condensed_hessians", "design_tube",
    "dlqr", "double_integrator", "facet_directions", "make_solver", "reference_gain",
    "reference_window", "rpi_outer_approximation", "terminal_weight",
]
