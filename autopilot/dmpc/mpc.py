"""Robust tube MPC of Ariola et al. (2016), eqs. (15)-(19), condensed and prestabilised.

Decision variables are x^(t) and u^(t..t+N-1) of (15). They are not handed to the solver as
they stand: the condensed Hessian of a double integrator in (x^(t), u^) has the powers of A in
it and its condition number grows like N^3 (1.4e3, 1.4e4, 5.7e4 for N = 10, 20, 30 with the
default weights, far worse with small R or large position weights). Everything is written in
deviation from the reference window (x~, u~) and the inputs are parameterised about the tube
gain::

    d_j = x^_j - x~_j,      u^_j = u~_j + K d_j + c_j,
    d_{j+1} = (A + BK) d_j + B c_j + r_j,     r_j = A x~_j + B u~_j - x~_{j+1}

(r_j = 0 for a window from the reference layer, kept for any other). The QP unknowns are
``[d_0; c_0..c_{N-1}]`` (or only ``c`` when x^(t) is fixed to the measurement). A + BK is Schur,
so the condensed rows decay instead of growing; with Q, R equal to the tube's LQR weights (the
defaults), P of (18) is the Riccati solution, the Hessian is block diagonal
(``2 diag(P, R + B'PB, ...)``, condition number 4.7 whatever N) and the unconstrained optimum
is c = 0.

Constraints (all linear, all support-function based, see :mod:`autopilot.dmpc.tube`):

* (15b) x^_j in X (-) eps, j = 1..N-1: X the velocity polygon ``g_k . v <= V_max``.
* inputs u^_j in U (-) K eps, j = 0..N-1: U the polygon ``g_k . a <= a_max`` (4 facets = box).
* (15c) x(t) - x^(t) in eps, through the outer polytope of eps on :func:`facet_directions`.
* (15d) |C (x^_j - x~_j)| <= Delta_z componentwise, j = 1..N-1.
* (15e) x^_N - x~_N in kappa * eps (read as the terminal condition of Mayne et al., as NOTES.md).
* Keep-out (ours, docs/dmpc.md): circles the nominal positions stay out of (the obstacles, grown
  by the aircraft's radius and delta_i), as half-planes ``n_j . (p^_j - c_j) >= r`` with ``n_j``
  from the circle's centre to x~_j. Added lazily: only when the plan solved without them enters
  a circle is the QP solved again with the rows of the steps that can reach it; when that one is
  infeasible, the plan without them stands (counted).

Applied input (19): ``u = u^(t|t) + K (x(t) - x^(t))``, clipped into U as a last guard.

Where the QP's unconstrained minimiser meets every row (most steps), the step is one product
with a matrix built once (:meth:`TubeMPC._explicit_map`): the region of the explicit MPC where
the law is the unconstrained one. Elsewhere the QP is solved.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from autopilot.dmpc.model import NU, NX, FloatArray, NominalModel, double_integrator
from autopilot.dmpc.qp import (
    SOLVER_NAMES,
    Clock,
    QPProblem,
    QPResult,
    QPSolver,
    SolveStatus,
    make_solver,
)
from autopilot.dmpc.state_reference import PARAMS as REFERENCE_PARAMS
from autopilot.dmpc.state_reference import ReferenceConfig
from autopilot.dmpc.tube import PARAMS as TUBE_PARAMS
from autopilot.dmpc.tube import Tube, TubeConfig, design_tube, facet_directions
from autopilot.params import Param

PARAMS = (
    Param("DMPC_N", 20, "", 2, 100, "Prediction horizon N of the tube MPC (outer steps)", int),
    Param("DMPC_TAU", 1.0, "s", 0.05, 10.0,
          "Outer-loop period tau: reference generation, reference layer and tube MPC"),
    Param("DMPC_Q_POS", 1.0, "1/m^2", 0.0, 1e6, "MPC state weight Q on position deviation"),
    Param("DMPC_Q_VEL", 2.0, "s^2/m^2", 0.0, 1e6, "MPC state weight Q on velocity deviation"),
    Param("DMPC_R", 2.0, "s^4/m^2", 1e-6, 1e6, "MPC input weight R on acceleration deviation"),
    Param("DMPC_DZ", 50.0, "m", 0.01, 1e4,
          "Delta_z (15d): bound on |x^ - x~| and |y^ - y~| of the nominal plan"),
    Param("DMPC_KAPPA", 1.0, "", 0.01, 100.0,
          "kappa (15e): terminal set x^(N) - x~(N) in kappa*eps"),
    Param("DMPC_A_MAX", 6.0, "m/s^2", 0.1, 30.0,
          "Input set U: |a| <= A_MAX along each facet direction (0.6 g: a 31 deg bank turn; "
          "the inner loop banks to 35 deg)"),
    Param("DMPC_V_MAX", 46.0, "m/s", 1.0, 200.0,
          "State set X: ground speed <= V_MAX along each facet direction (max cruise)"),
    Param("DMPC_V_FACETS", 8, "", 4, 64,
          "Facets of the velocity polygon of X (even; 4 = box |vx|,|vy| <= V_MAX)", int),
    Param("DMPC_A_FACETS", 4, "", 4, 64,
          "Facets of the input polygon U (even; 4 = box |ax|,|ay| <= A_MAX)", int),
    Param("DMPC_SOLVER", 0, "", 0, 3,
          "QP back end: 0 daqp (persistent), 1 proxsuite (persistent), 2 qpsolvers:daqp, "
          "3 qpsolvers:proxqp (a step whose unconstrained optimum meets every row needs none: "
          "docs/dmpc.md)", int),
    Param("DMPC_ZACC_FRAC", 0.5, "", 0.01, 1.0,
          "Set Z (1d): the next reference point's second difference stays within this fraction "
          "of the tightened input bound"),
    Param("DMPC_FREE_X0", 1, "", 0, 1,
          "1: x^(t) is a decision variable, as (15); 0: x^(t) = measured x (nominal MPC)", int),
)

ALL_PARAMS = TUBE_PARAMS + REFERENCE_PARAMS + PARAMS
"""Every parameter of the dmpc package, in declaration order."""


@dataclass(frozen=True, slots=True)
class DMPCConfig:
    """Numbers of the tube MPC and of its tube and reference layer (see :data:`ALL_PARAMS`)."""

    n: int = 20
    tau: float = 1.0
    q_pos: float = 1.0
    q_vel: float = 2.0
    r: float = 2.0
    dz: float = 50.0
    kappa: float = 1.0
    a_max: float = 6.0
    v_max: float = 46.0
    v_facets: int = 8
    a_facets: int = 4
    solver: str = "daqp"
    zacc_frac: float = 0.5
    free_initial_state: bool = True
    tube: TubeConfig = field(default_factory=TubeConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)

    @staticmethod
    def from_params(values: Mapping[str, float]) -> DMPCConfig:
        """Build from parameter values by name (e.g. a ParamStore's items); missing -> default."""
        v = {p.name: p.default for p in ALL_PARAMS}
        v.update(values)
        tube = TubeConfig(w_pos=float(v["DMPC_W_POS"]), w_vel=float(v["DMPC_W_VEL"]),
                          qk_pos=float(v["DMPC_QK_POS"]), qk_vel=float(v["DMPC_QK_VEL"]),
                          rk=float(v["DMPC_RK"]), rpi_eps=float(v["DMPC_RPI_EPS"]))
        ref = ReferenceConfig(q_pos=float(v["DMPC_RQ_POS"]), q_vel=float(v["DMPC_RQ_VEL"]),
                              q_int=float(v["DMPC_RQ_INT"]), r=float(v["DMPC_RR"]),
                              feedforward=bool(int(v["DMPC_REF_FF"])))
        return DMPCConfig(
            n=int(v["DMPC_N"]), tau=float(v["DMPC_TAU"]), q_pos=float(v["DMPC_Q_POS"]),
            q_vel=float(v["DMPC_Q_VEL"]), r=float(v["DMPC_R"]), dz=float(v["DMPC_DZ"]),
            kappa=float(v["DMPC_KAPPA"]), a_max=float(v["DMPC_A_MAX"]),
            v_max=float(v["DMPC_V_MAX"]), v_facets=int(v["DMPC_V_FACETS"]),
            a_facets=int(v["DMPC_A_FACETS"]), solver=SOLVER_NAMES[int(v["DMPC_SOLVER"])],
            zacc_frac=float(v["DMPC_ZACC_FRAC"]), free_initial_state=bool(int(v["DMPC_FREE_X0"])),
            tube=tube, reference=ref,
        )

    def weights(self) -> tuple[FloatArray, FloatArray]:
        """``(Q, R)`` of the cost (15)."""
        return (np.diag([self.q_pos, self.q_vel, self.q_pos, self.q_vel]),
                self.r * np.eye(NU))


@dataclass(frozen=True, slots=True)
class MPCResult:
    """Frozen outcome of one :meth:`TubeMPC.step`.

    Attributes
    ----------
    applied_u : ndarray
        Acceleration to command, (2,), always finite.
    x_hat0 : ndarray
        Nominal initial state x^(t), (4,).
    u_hat : ndarray
        Nominal inputs u^(t..t+N-1), (N, 2).
    x_hat : ndarray
        Predicted nominal states x^(t..t+N), (N+1, 4).
    status : SolveStatus
        OPTIMAL, or the FALLBACK_* used.
    solve_time_s : float
        QP time by the solver's clock (0 when no solve was attempted).
    fallback : bool
        True when ``applied_u`` does not come from this step's QP.
    qp_status : SolveStatus
        Raw outcome of the QP (OPTIMAL, INFEASIBLE or FAILED).
    iterations : int or None
        Solver iterations.
    active : tuple of str
        Labels of the active constraints (see :attr:`TubeMPC.constraint_labels`).
    cost : float or None
        Value of the cost (15) of the optimal plan.
    keep_out_rows : int
        Keep-out rows in the QP that gave the plan: 0 when the plan solved without them stays
        out of every circle (or when none were given), -1 when it does not and the QP with
        them was infeasible (the plan without them is applied).
    """

    applied_u: FloatArray
    x_hat0: FloatArray
    u_hat: FloatArray
    x_hat: FloatArray
    status: SolveStatus
    solve_time_s: float
    fallback: bool
    qp_status: SolveStatus
    iterations: int | None
    active: tuple[str, ...]
    cost: float | None
    keep_out_rows: int = 0


@dataclass(frozen=True, slots=True)
class KeepOut:
    """A circle the nominal positions x^(t+1..t+N) keep out of (planar NE, metres, seconds).

    Its centre moves at constant velocity from ``centre_ne_m`` at the step's time t, unless
    ``track_ne_m`` gives the centre at every step. Plain floats: most steps only check the
    plan against it, and that costs less than building arrays would.

    Attributes
    ----------
    centre_ne_m : tuple of float
        Centre at time t.
    velocity_ne_m_s : tuple of float
        Centre's velocity.
    radius_m : float
        Radius the aircraft's nominal position stays outside of (the obstacle's radius grown
        by every margin wanted: the aircraft's radius, delta_i).
    track_ne_m : ndarray, optional
        ``(N+1, 2)``: the centre at step ``j`` (time ``t + j tau``), for a centre that does not
        move at constant velocity.
    """

    centre_ne_m: tuple[float, float]
    velocity_ne_m_s: tuple[float, float]
    radius_m: float
    track_ne_m: FloatArray | None = None

    def centres(self, n: int, tau: float) -> FloatArray:
        """``(n+1, 2)``: the centre at steps ``0..n``."""
        if self.track_ne_m is not None:
            return np.asarray(self.track_ne_m, dtype=float).reshape(n + 1, 2)
        j = tau * np.arange(n + 1)[:, None]
        return np.array(self.centre_ne_m, dtype=float) + j * np.array(self.velocity_ne_m_s,
                                                                        dtype=float)


KEEP_OUT_TOL_M = 0.05
"""How far inside a keep-out circle a plan may be (rounding, the solver's tolerance) before
the QP is solved again with the circle's rows."""

_ONE = np.ones(1)
_ONE.setflags(write=False)
"""The constant input of :meth:`TubeMPC._explicit`'s product."""


def half_directions(m: int) -> FloatArray:
    """Unit 2-D directions at ``2 pi k / m``, ``k < m/2``: one of each +- pair of an m-gon."""
    if m < 4 or m % 2:
        raise ValueError(f"polygon facet count must be even and >= 4, got {m}")
    th = 2.0 * np.pi * np.arange(m // 2) / m
    return np.column_stack([np.cos(th), np.sin(th)])


def _prestabilised_maps(
    model: NominalModel, K: FloatArray, n: int, free_x0: bool
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Maps of the condensed deviation dynamics.

    Returns ``(Lz, Ld, Lr, Mz)``: stacked deviations ``D = Lz z + Ld d0 + Lr r`` (Ld only used when
    d0 is fixed) and input deviations ``V = Mz z + Kbar (Ld d0 + Lr r)[:4N]``.
    """
    phi = model.A + model.B @ K
    nd = NX if free_x0 else 0
    nz = nd + NU * n
    pw = [np.eye(NX)]
    for _ in range(n):
        pw.append(phi @ pw[-1])
    Lc = np.zeros(((n + 1) * NX, NU * n))
    Lr = np.zeros(((n + 1) * NX, NX * n))
    Ld = np.zeros(((n + 1) * NX, NX))
    for j in range(n + 1):
        rj = slice(j * NX, (j + 1) * NX)
        Ld[rj] = pw[j]
        for i in range(j):
            Lc[rj, i * NU:(i + 1) * NU] = pw[j - 1 - i] @ model.B
            Lr[rj, i * NX:(i + 1) * NX] = pw[j - 1 - i]
    Lz = np.hstack([Ld, Lc]) if free_x0 else Lc
    Kbar = np.kron(np.eye(n), K)
    Ec = np.zeros((NU * n, nz))
    Ec[:, nd:] = np.eye(NU * n)
    Mz = Kbar @ Lz[: NX * n] + Ec
    return Lz, Ld, Lr, Mz


def condensed_hessians(
    model: NominalModel, Q: FloatArray, R: FloatArray, P: FloatArray, K: FloatArray, n: int
) -> tuple[FloatArray, FloatArray]:
    """Condensed Hessians of (15) over ``(x^(t), u^)``: (prestabilised, naive), for diagnostics.

    Naive: unknowns ``[x^_0; u^_0..u^_{N-1}]`` with ``x^_j = A^j x^_0 + sum A^{j-1-i} B u^_i``.
    Prestabilised: unknowns ``[d_0; c]`` as this module solves it.
    """
    Wx = scipy.linalg.block_diag(*([Q] * n + [P]))
    Wu = np.kron(np.eye(n), R)
    Lz, _, _, Mz = _prestabilised_maps(model, K, n, True)
    H_pre = 2.0 * (Lz.T @ Wx @ Lz + Mz.T @ Wu @ Mz)
    zero_k = np.zeros_like(K)
    Lx, _, _, Mu = _prestabilised_maps(model, zero_k, n, True)  # K = 0 is the naive map
    H_naive = 2.0 * (Lx.T @ Wx @ Lx + Mu.T @ Wu @ Mu)
    return H_pre, H_naive


class TubeMPC:
    """The robust tube MPC (15)-(19) of one aircraft, with its solver workspace and last plan.

    Parameters
    ----------
    config : DMPCConfig
        All numbers; ``tau``, ``N`` and ``solver`` below override it when given.
    tau : float, optional
        Outer period (s).
    N : int, optional
        Horizon.
    solver : str or QPSolver, optional
        Back-end name (:func:`autopilot.dmpc.qp.make_solver`) or an instance.
    clock : callable, optional
        Time source for ``solve_time_s`` (default: the solver module's ``time.perf_counter``).

    Raises
    ------
    ValueError
        When the tube leaves nothing of X or U after tightening (W too large).
    """

    def __init__(
        self,
        config: DMPCConfig,
        tau: float | None = None,
        N: int | None = None,
        solver: str | QPSolver | None = None,
        clock: Clock | None = None,
    ) -> None:
        cfg = replace(config, tau=config.tau if tau is None else float(tau),
                      n=config.n if N is None else int(N))
        if isinstance(solver, str):
            cfg = replace(cfg, solver=solver)
        self.config = cfg
        self.N = n = cfg.n
        if n < 1:
            raise ValueError(f"N must be >= 1, got {n}")
        self.model = double_integrator(cfg.tau)
        self.Q, self.R = cfg.weights()
        self.tube: Tube = design_tube(self.model, cfg.tube, self.Q, self.R)
        self.K = self.tube.K
        if isinstance(solver, str) or solver is None:
            self.solver: QPSolver = (make_solver(cfg.solver) if clock is None
                                     else make_solver(cfg.solver, clock))
        else:
            self.solver = solver
        self._build()
        # The keep-out QP has rows that change every step: a workspace of its own, so the
        # plain QP's (set up once) is kept.
        try:
            self._keep_solver: QPSolver = make_solver(self.solver.name, clock, persistent=False) \
                if clock is not None else make_solver(self.solver.name, persistent=False)
        except ValueError:  # a back end not made by name: share it
            self._keep_solver = self.solver
        self.keep_out_solves = 0
        """Steps whose plan needed the keep-out rows."""
        self.keep_out_failures = 0
        """Of those, the ones whose QP with the rows was infeasible or failed."""
        self._plan: tuple[FloatArray, FloatArray] | None = None  # (x_hat, u_hat)
        self._zset: tuple[FloatArray, list[tuple[float, float, float, bool]]] | None = None
        """(G, its rows as (g0, g1, constant part of g, a speed row?)) of
        :meth:`reference_point_set`."""
        self._shifts = 0
        self.step_count = 0
        self.fallback_count = 0
        self.consecutive_fallbacks = 0

    # -- construction -------------------------------------------------------------------------

    def _build(self) -> None:
        cfg, n, eps = self.config, self.N, self.tube.eps
        free = cfg.free_initial_state
        Lz, Ld, Lr, Mz = _prestabilised_maps(self.model, self.K, n, free)
        self._Lz, self._Ld, self._Lr = Lz, Ld, Lr
        self._Kbar = np.kron(np.eye(n), self.K)
        self._Ly = np.vstack([Lz, Mz])
        W = scipy.linalg.block_diag(*([self.Q] * n + [self.tube.P] + [self.R] * n))
        self._W = W
        H = 2.0 * self._Ly.T @ W @ self._Ly
        self._H = 0.5 * (H + H.T)
        # Y' W Y as diag(W) . Y^2 plus the terminal block's off-diagonal part: Q and R are
        # diagonal (DMPCConfig.weights), P is not. Reading the 124 x 124 W, or its blocks one
        # by one, costs more than the arithmetic.
        self._w_diag = np.ascontiguousarray(np.diag(W))
        self._p_off = self.tube.P - np.diag(np.diag(self.tube.P))
        nD, nV = (n + 1) * NX, n * NU
        ny = nD + nV

        rows: list[FloatArray] = []  # each: block of rows over Y = [D; V]
        lo: list[FloatArray] = []
        hi: list[FloatArray] = []
        sx: list[FloatArray] = []  # coefficient on the x~ window (flattened)
        su: list[FloatArray] = []  # coefficient on the u~ window (flattened)
        sm: list[FloatArray] = []  # coefficient on x(t) - x~(t)
        labels: list[str] = []

        def add(block: FloatArray, b_lo: FloatArray, b_hi: FloatArray, cx: FloatArray,
                cu: FloatArray, cm: FloatArray, names: list[str]) -> None:
            rows.append(block)
            lo.append(b_lo)
            hi.append(b_hi)
            sx.append(cx)
            su.append(cu)
            sm.append(cm)
            labels.extend(names)

        # (15b) velocity polygon of X, tightened by eps, j = 1..N-1.
        gv2 = half_directions(cfg.v_facets)
        Gv = np.zeros((len(gv2), NX))
        Gv[:, 1], Gv[:, 3] = gv2[:, 0], gv2[:, 1]
        v_hi = cfg.v_max - eps.support(Gv)
        v_lo = -(cfg.v_max - eps.support(-Gv))
        # U tightened by K eps: h_{K eps}(g) = h_eps(K^T g).
        Gu = half_directions(cfg.a_facets)
        a_hi = cfg.a_max - eps.support(Gu @ self.K)
        a_lo = -(cfg.a_max - eps.support(-Gu @ self.K))
        if np.any(v_hi <= 0.0) or np.any(a_hi <= 0.0) or np.any(v_lo >= 0) or np.any(a_lo >= 0):
            raise ValueError(
                f"tube too large: tightened speed bound {v_hi.min():.3g} m/s, input bound "
                f"{a_hi.min():.3g} m/s^2 (reduce W or retune the tube gain)")
        self.v_max_tight = float(v_hi.min())
        self.a_max_tight = float(a_hi.min())
        self._Gu_full = np.vstack([Gu, -Gu])
        for j in range(1, n):
            blk = np.zeros((len(Gv), ny))
            blk[:, j * NX:(j + 1) * NX] = Gv
            cx = np.zeros((len(Gv), nD))
            cx[:, j * NX:(j + 1) * NX] = Gv
            add(blk, v_lo, v_hi, cx, np.zeros((len(Gv), nV)), np.zeros((len(Gv), NX)),
                [f"vel[j={j},k={k}]" for k in range(len(Gv))])
        for j in range(n):
            blk = np.zeros((len(Gu), ny))
            blk[:, nD + j * NU:nD + (j + 1) * NU] = Gu
            cu = np.zeros((len(Gu), nV))
            cu[:, j * NU:(j + 1) * NU] = Gu
            add(blk, a_lo, a_hi, np.zeros((len(Gu), nD)), cu, np.zeros((len(Gu), NX)),
                [f"input[j={j},k={k}]" for k in range(len(Gu))])
        # (15c): Df (x - x~_0 - d_0) in [lo_e, hi_e]; trivially true when d_0 = x - x~_0.
        Df, e_lo, e_hi = eps.outer_polytope(facet_directions())
        if free:
            blk = np.zeros((len(Df), ny))
            blk[:, :NX] = -Df
            add(blk, e_lo, e_hi, np.zeros((len(Df), nD)), np.zeros((len(Df), nV)), Df,
                [f"tube0[k={k}]" for k in range(len(Df))])
        # (15d) position deviation box, j = 1..N-1.
        for j in range(1, n):
            blk = np.zeros((2, ny))
            blk[:, j * NX:(j + 1) * NX] = self.model.C
            add(blk, np.full(2, -cfg.dz), np.full(2, cfg.dz), np.zeros((2, nD)),
                np.zeros((2, nV)), np.zeros((2, NX)), [f"dz[j={j},x]", f"dz[j={j},y]"])
        # (15e) terminal: d_N in kappa * eps.
        blk = np.zeros((len(Df), ny))
        blk[:, n * NX:(n + 1) * NX] = Df
        add(blk, cfg.kappa * e_lo, cfg.kappa * e_hi, np.zeros((len(Df), nD)),
            np.zeros((len(Df), nV)), np.zeros((len(Df), NX)),
            [f"terminal[k={k}]" for k in range(len(Df))])

        Rm = np.vstack(rows)
        self._Rm = Rm
        self._Acon = Rm @ self._Ly
        self._lo0, self._hi0 = np.concatenate(lo), np.concatenate(hi)
        self._Sx, self._Su, self._Sm = np.vstack(sx), np.vstack(su), np.vstack(sm)
        self.constraint_labels: tuple[str, ...] = tuple(labels)
        # The QP's data are affine (here linear) in [x; vec x~; vec u~]: one product per step
        # gives [yoff; f; const] (:meth:`_terms` on unit inputs, so the same numbers).
        nin = NX + (n + 1) * NX + n * NU
        cols = []
        for k in range(nin):
            e = np.zeros(nin)
            e[k] = 1.0
            xr_k = e[NX:NX + (n + 1) * NX].reshape(n + 1, NX)
            cols.append(np.concatenate(self._terms(e[:NX], xr_k, e[NX + (n + 1) * NX:]
                                                   .reshape(n, NU))))
        self._M = np.ascontiguousarray(np.column_stack(cols))
        self._ny, self._nf = ny, self._H.shape[0]
        # Rows of Ly giving the nominal position deviations C d_j, j = 1..N: (N, 2, nf).
        self._Ly_pos = np.ascontiguousarray(np.stack(
            [Lz[[j * NX, j * NX + 2]] for j in range(1, n + 1)]))
        # Box (15d) reach: how far x^_j can be from x~_j (the terminal set is smaller).
        self._reach_m = math.sqrt(2.0) * cfg.dz
        self._F: FloatArray | None = None
        """``_M`` composed with the reference layer's map (:meth:`bind_reference`)."""
        self._E: FloatArray | None = None
        """The unconstrained region's law (:meth:`_explicit_map`), once the map is bound."""
        self._E_rows = (0, 0, 0)
        """Where ``_E``'s blocks end: the constraint rows, the plan's, the applied input's."""
        self.explicit_steps = 0
        """Steps settled in the unconstrained region, with no QP solve (:meth:`_explicit`)."""
        # Read-only: the solver keeps its factorisation while it is handed the same objects.
        for a in (self._H, self._Acon):
            a.setflags(write=False)

    # -- the step -------------------------------------------------------------------------------

    def qp_problem(
        self, x_measured: ArrayLike, x_ref_window: ArrayLike, u_ref_window: ArrayLike
    ) -> QPProblem:
        """The condensed QP of (15) for this step (unknowns ``[d_0; c]`` or ``c``)."""
        x, xr, ur = self._check(x_measured, x_ref_window, u_ref_window)
        return self._problem(x, xr, ur)[0]

    def _check(
        self, x: ArrayLike, xr: ArrayLike, ur: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        xa = np.asarray(x, dtype=float).reshape(-1)
        xra = np.asarray(xr, dtype=float)
        ura = np.asarray(ur, dtype=float)
        n = self.N
        if xa.shape != (NX,) or xra.shape != (n + 1, NX) or ura.shape != (n, NU):
            raise ValueError(
                f"want x (4,), x_ref_window ({n + 1}, 4), u_ref_window ({n}, 2); got "
                f"{xa.shape}, {xra.shape}, {ura.shape}")
        return xa, xra, ura

    def _terms(
        self, x: FloatArray, xr: FloatArray, ur: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(yoff, f, const)`` of the step: the offset of ``Y = Ly c + yoff``, the linear cost
        and the shift of the bounds, from the definitions (``_M`` holds them as one matrix)."""
        A, B = self.model.A, self.model.B
        n = self.N
        r = (xr[:-1] @ A.T + ur @ B.T - xr[1:]).reshape(-1)  # model residual of the window
        dm = x - xr[0]
        off = self._Lr @ r
        if not self.config.free_initial_state:
            off = off + self._Ld @ dm
        yoff = np.concatenate([off, self._Kbar @ off[: NX * n]])
        f = 2.0 * self._Ly.T @ (self._W @ yoff)
        const = self._Rm @ yoff + self._Sx @ xr.reshape(-1) + self._Su @ ur.reshape(-1) \
            + self._Sm @ dm
        return yoff, f, const

    def bind_reference(self, window_map: FloatArray) -> None:
        """Fold the reference layer's linear map into the step's product.

        ``window_map`` (``StateReference.window_map``) gives ``[vec x~(t..t+N); vec
        u~(t..t+N-1); ...] = window_map @ s`` for the layer's input ``s``. A step given that
        ``s`` (``step(..., source=s)``) then makes its QP data as ``F @ [x; s]`` with ``F = M
        [I, 0; 0, window_map]`` built here once: 354 x 52 numbers in place of 354 x 128 at
        N = 20, the step's largest matrix (which a swarm's many processes keep evicting from
        the cache). The same data up to rounding."""
        n = self.N
        nr = (n + 1) * NX + n * NU
        wm = np.asarray(window_map, dtype=float)
        if wm.ndim != 2 or wm.shape[0] < nr:
            raise ValueError(f"want a window map with at least {nr} rows, got {wm.shape}")
        self._F = np.ascontiguousarray(np.hstack([self._M[:, :NX], self._M[:, NX:] @ wm[:nr]]))
        self._E = self._explicit_map(wm[:nr])

    def _explicit_map(self, wm: FloatArray) -> FloatArray | None:
        """The step's law where no row of (15) is active, as one matrix on ``[x; s; 1]``.

        The QP's unconstrained minimiser ``c* = -H^-1 f`` is linear in ``v = [x; s]`` (``f``
        is, through ``F``), and so is all that a step makes of it: the rows' values ``A c* +
        const``, the plan ``x^, u^`` (the window ``wm v`` plus ``Y = Ly c* + yoff``), the
        applied input (19) before its clip, the clip's polygon values, and ``C Y`` with ``C'C
        = W`` (the cost (15) is ``|C Y|^2``). A strictly convex QP whose unconstrained
        minimiser meets every row has it for its solution (no row active): there the MPC is
        this matrix, the region of the explicit MPC where the unconstrained law holds (with
        the default weights, the LQ law). 80 % of the bench flight's steps are there; one
        product settles them where the QP's data, a back end's call and the plan's assembly
        took some 35 small numpy calls. The constraint rows are scaled to ``|row| <= 1``
        (centred on the middle of their bounds). None when a row has no room (lo = hi) or an
        infinite bound: such a problem always goes to the QP."""
        assert self._F is not None
        n, ny, nf = self.N, self._ny, self._nf
        F = self._F
        nv = F.shape[1]
        half = 0.5 * (self._hi0 - self._lo0)
        mid = 0.5 * (self._hi0 + self._lo0)
        if not (np.isfinite(half).all() and np.isfinite(mid).all() and (half > 0.0).all()):
            return None
        try:
            chol = np.linalg.cholesky(self._H)
        except np.linalg.LinAlgError:
            return None
        U = -scipy.linalg.cho_solve((chol, True), F[ny:ny + nf])  # c* = U v
        Ec = self._Acon @ U + F[ny + nf:]  # A c* + const: the rows' values
        EY = self._Ly @ U + F[:ny]  # Y = [D; V]
        Exu = EY + np.hstack([np.zeros((wm.shape[0], NX)), wm])  # [vec x^; vec u^]
        nD = (n + 1) * NX
        Eu = Exu[nD:nD + NU] + self.K @ (np.eye(NX, nv) - Exu[:NX])  # u^_0 + K (x - x^_0)
        lam, vec = np.linalg.eigh(self._W)
        keep = lam > 0.0
        C = np.sqrt(lam[keep])[:, None] * vec[:, keep].T  # C'C = W (W is PSD)
        blocks = [Ec / half[:, None], Exu, Eu, self._Gu_full @ Eu, C @ EY]
        const = np.zeros(sum(b.shape[0] for b in blocks))
        const[: len(mid)] = -mid / half
        E = np.ascontiguousarray(np.hstack([np.vstack(blocks), const[:, None]]))
        if not bool(np.isfinite(E).all()):
            return None
        m = Ec.shape[0]
        self._E_rows = (m, m + Exu.shape[0], m + Exu.shape[0] + NU)
        E.setflags(write=False)
        return E

    def _problem(
        self, x: FloatArray, xr: FloatArray, ur: FloatArray, source: FloatArray | None = None
    ) -> tuple[QPProblem, FloatArray]:
        if source is not None and self._F is not None:
            y = self._F @ np.concatenate((x, source))
        else:
            y = self._M @ np.concatenate([x, xr.reshape(-1), ur.reshape(-1)])
        ny, nf = self._ny, self._nf
        const = y[ny + nf:]
        prob = QPProblem(H=self._H, f=y[ny:ny + nf], A=self._Acon, lo=self._lo0 - const,
                         hi=self._hi0 - const)
        return prob, y[:ny]

    def step(
        self, x_measured: ArrayLike, x_ref_window: ArrayLike, u_ref_window: ArrayLike,
        source: FloatArray | None = None, keep_out: Sequence[KeepOut] = (),
    ) -> MPCResult:
        """One outer step: solve (15), apply (19); on any failure fall back, never raise.

        Parameters
        ----------
        x_measured : array_like
            Measured state x(t) = [x, vx, y, vy] (4,).
        x_ref_window : array_like
            x~(t..t+N), (N+1, 4), from the reference layer.
        u_ref_window : array_like
            u~(t..t+N-1), (N, 2).
        source : ndarray, optional
            The reference layer's input the window was made from
            (``ReferenceWindow.source``), for the product of :meth:`bind_reference`; it
            must be the one that gave ``x_ref_window`` and ``u_ref_window``.
        keep_out : sequence of KeepOut
            Circles the plan keeps out of (see the module docstring).

        Returns
        -------
        MPCResult
            ``applied_u`` is finite whatever the inputs' values (shapes must be right).
        """
        x, xr, ur = self._check(x_measured, x_ref_window, u_ref_window)
        self.step_count += 1
        if source is not None and self._E is not None:
            got = self._explicit(x, source)
            if got is not None:
                if keep_out:
                    got = self._keep_out(x, xr, ur, None, None, got, keep_out, source)
                self.consecutive_fallbacks = 0
                return got
        # One sum settles nearly every step (a NaN or inf anywhere makes it non-finite); only
        # a non-finite sum is looked at element by element (finite values whose sum overflows).
        if math.isfinite(float(x.sum()) + float(xr.sum()) + float(ur.sum())) or (
                np.isfinite(x).all() and np.isfinite(xr).all() and np.isfinite(ur).all()):
            prob, yoff = self._problem(x, xr, ur, source)
            res = self.solver.solve(prob)
        else:
            res = QPResult(SolveStatus.FAILED, None, None, 0.0, None, (), self.solver.name,
                           "non-finite measurement or reference")
            yoff = np.zeros(0)
        if res.status is SolveStatus.OPTIMAL and res.solution is not None:
            out = self._from_solution(x, xr, ur, res, yoff)
            if out is not None and keep_out:
                out = self._keep_out(x, xr, ur, prob, yoff, out, keep_out, source)
            if out is not None:
                self.consecutive_fallbacks = 0
                return out
            res = replace(res, status=SolveStatus.FAILED, solution=None)
        return self._fallback(x, xr, ur, res)

    def _explicit(self, x: FloatArray, source: FloatArray) -> MPCResult | None:
        """The step by :meth:`_explicit_map`'s law when ``x`` and ``source`` lie in its region
        (every row of (15) met by the unconstrained minimiser), else None (then the QP)."""
        assert self._E is not None
        e = self._E @ np.concatenate((x, source, _ONE))
        m, mp, mu = self._E_rows
        # False for a NaN anywhere; a NaN or inf beyond the rows shows in the sum.
        if not (float(np.abs(e[:m]).max(initial=0.0)) <= 1.0 and math.isfinite(float(e.sum()))):
            return None
        n = self.N
        nD = (n + 1) * NX
        x_hat = e[m:m + nD].reshape(n + 1, NX)
        u_hat = e[m + nD:mp].reshape(n, NU)
        ng = self._Gu_full.shape[0]
        u = self._scale_into_u(e[mp:mu], float(e[mu:mu + ng].max()))  # polygon values: E's
        cy = e[mu + ng:]
        self._plan = (x_hat, u_hat)
        self._shifts = 0
        self.explicit_steps += 1
        return MPCResult(
            applied_u=u, x_hat0=x_hat[0].copy(), u_hat=u_hat, x_hat=x_hat,
            status=SolveStatus.OPTIMAL, solve_time_s=0.0, fallback=False,
            qp_status=SolveStatus.OPTIMAL, iterations=0, active=(), cost=float(cy @ cy))

    def _keep_out(
        self, x: FloatArray, xr: FloatArray, ur: FloatArray, prob: QPProblem | None,
        yoff: FloatArray | None, out: MPCResult, keep: Sequence[KeepOut],
        source: FloatArray | None = None,
    ) -> MPCResult:
        """``out`` if its plan stays out of every circle of ``keep``, else the plan of the QP
        with a half-plane for every step that can reach a circle (``out`` again, marked, when
        that QP has no solution). A circle with a non-finite number is left out. ``prob`` and
        ``yoff`` are the step's QP (:meth:`_problem`), made here when the step had none (its
        plan came from :meth:`_explicit`)."""
        n, tau = self.N, self.config.tau
        # x^_1..x^_N positions as one flat list of plain floats: x1, y1, x2, y2, ...
        flat: list[float] = out.x_hat[1:, ::2].ravel().tolist()
        good = []
        inside = False
        for k in keep:
            (cx, cy), (vx, vy), r = k.centre_ne_m, k.velocity_ne_m_s, k.radius_m
            if not math.isfinite(cx + cy + vx + vy + r):
                continue
            good.append(k)
            if inside:
                continue
            if k.track_ne_m is not None:
                cs = k.centres(n, tau)[1:]
                d2 = float((np.square(cs - np.reshape(flat, (n, 2))).sum(axis=1)).min())
                inside = not math.sqrt(d2) - r >= -KEEP_OUT_TOL_M  # NaN counts as inside
                continue
            lim = (r - KEEP_OUT_TOL_M) ** 2
            sx, sy = vx * tau, vy * tau
            ox, oy = cx, cy
            for j in range(n):
                ox += sx
                oy += sy
                dx = flat[2 * j] - ox
                dy = flat[2 * j + 1] - oy
                if dx * dx + dy * dy < lim:
                    inside = True
                    break
        if not inside:
            return out
        self.keep_out_solves += 1
        if prob is None or yoff is None:
            prob, yoff = self._problem(x, xr, ur, source)
        c = np.stack([k.centres(n, tau)[1:] for k in good])  # (k, N, 2), steps 1..N
        radii = np.array([k.radius_m for k in good])
        # The rows: the steps whose x~_j is within the box's reach of a circle, the normal
        # from the centre to x~_j (x~ lies on the way round; the plan is pushed out along it).
        ref = xr[1:, ::2]
        d = ref - c
        dist = np.hypot(d[..., 0], d[..., 1])
        hs, js = np.nonzero((dist < radii[:, None] + self._reach_m) & (dist > 1e-6))
        nrm = d[hs, js] / dist[hs, js, None]  # (m, 2)
        G = np.einsum("mi,mif->mf", nrm, self._Ly_pos[js])
        pos_off = yoff[: (n + 1) * NX].reshape(n + 1, NX)[1:, ::2]  # C yoff_j
        lo = radii[hs] + np.einsum("mi,mi->m", nrm, c[hs, js] - ref[js] - pos_off[js])
        big = QPProblem(H=prob.H, f=prob.f, A=np.vstack([prob.A, G]),
                        lo=np.concatenate([prob.lo, lo]),
                        hi=np.concatenate([prob.hi, np.full(len(lo), np.inf)]))
        res = self._keep_solver.solve(big)
        got = None
        if res.status is SolveStatus.OPTIMAL and res.solution is not None:
            labels = self.constraint_labels + tuple(
                f"keep_out[h={h},j={j + 1}]" for h, j in zip(hs.tolist(), js.tolist(),
                                                            strict=True))
            got = self._from_solution(x, xr, ur, res, yoff, labels)
        if got is None:
            self.keep_out_failures += 1
            return replace(out, keep_out_rows=-1)
        return replace(got, keep_out_rows=len(lo),
                       solve_time_s=out.solve_time_s + got.solve_time_s)

    def _from_solution(
        self, x: FloatArray, xr: FloatArray, ur: FloatArray, res: QPResult, yoff: FloatArray,
        labels: tuple[str, ...] | None = None,
    ) -> MPCResult | None:
        assert res.solution is not None
        n = self.N
        Y = self._Ly @ res.solution + yoff
        D = Y[: (n + 1) * NX].reshape(n + 1, NX)
        V = Y[(n + 1) * NX:].reshape(n, NU)
        x_hat = xr + D
        u_hat = ur + V
        u = self._clip(u_hat[0] + self.K @ (x - x_hat[0]))
        if not math.isfinite(float(u.sum()) + float(x_hat.sum())):
            return None
        self._plan = (x_hat, u_hat)
        self._shifts = 0
        dn = D[n]
        cost = float((Y * self._w_diag) @ Y) + float(dn @ (self._p_off @ dn))
        return MPCResult(
            applied_u=u, x_hat0=x_hat[0].copy(), u_hat=u_hat, x_hat=x_hat,
            status=SolveStatus.OPTIMAL, solve_time_s=res.solve_time_s, fallback=False,
            qp_status=res.status, iterations=res.iterations,
            active=tuple((labels or self.constraint_labels)[i] for i in res.active),
            cost=cost)

    def _propagate(self, x0: FloatArray, us: FloatArray) -> FloatArray:
        xs = np.zeros((len(us) + 1, NX))
        xs[0] = x0
        for j, u in enumerate(us):
            xs[j + 1] = self.model.A @ xs[j] + self.model.B @ u
        return xs

    def _fallback(
        self, x: FloatArray, xr: FloatArray, ur: FloatArray, res: QPResult
    ) -> MPCResult:
        self.fallback_count += 1
        self.consecutive_fallbacks += 1
        # A state beyond 10,000 km is a corrupted measurement, not a place: propagating it would
        # overflow to inf.
        x_ok = bool(np.all(np.isfinite(x)) and np.max(np.abs(x)) < 1e7)
        # The shifted plan stays usable for N steps; after that it is only extrapolation.
        if self._plan is not None and self._shifts < self.N:
            x_prev, u_prev = self._plan
            u_hat = np.vstack([u_prev[1:], u_prev[-1:]])
            x_hat = self._propagate(x_prev[1], u_hat)
            u = u_hat[0] + (self.K @ (x - x_hat[0]) if x_ok else 0.0)
            self._plan = (x_hat, u_hat)
            self._shifts += 1
            status = SolveStatus.FALLBACK_SHIFTED
        else:
            self._plan = None
            u_hat = np.where(np.isfinite(ur), ur, 0.0)
            u_hat = np.array([self._clip(ui) for ui in u_hat])
            if np.all(np.isfinite(ur[0])):
                status = SolveStatus.FALLBACK_REFERENCE
                fb = self.K @ (x - xr[0]) if x_ok and np.all(np.isfinite(xr[0])) else 0.0
                u = ur[0] + fb
            else:
                status = SolveStatus.FALLBACK_HOLD
                u = np.zeros(NU)
            x0 = x if x_ok else (xr[0] if np.all(np.isfinite(xr[0])) else np.zeros(NX))
            x_hat = self._propagate(x0, u_hat)
        u = self._clip(np.asarray(u, dtype=float))
        if not np.all(np.isfinite(u)):
            u, status = np.zeros(NU), SolveStatus.FALLBACK_HOLD
        return MPCResult(
            applied_u=u, x_hat0=x_hat[0].copy(), u_hat=u_hat, x_hat=x_hat, status=status,
            solve_time_s=res.solve_time_s, fallback=True, qp_status=res.status,
            iterations=res.iterations, active=(), cost=None)

    def _clip(self, u: FloatArray) -> FloatArray:
        """Scale ``u`` radially into U (keeps its direction, i.e. the turn's sense)."""
        if not math.isfinite(float(u.sum())):
            return np.zeros(NU)
        return self._scale_into_u(u, float((self._Gu_full @ u).max()))

    def _scale_into_u(self, u: FloatArray, g_max: float) -> FloatArray:
        """``u`` scaled radially onto U when its largest polygon value ``g_max`` (``max Gu
        u``) is beyond ``a_max``, else a copy."""
        s = g_max / self.config.a_max
        return u / s if s > 1.0 else u.copy()

    def reset(self) -> None:
        """Forget the last plan and the solver's warm start (e.g. after a mode change)."""
        self._plan = None
        self._shifts = 0
        self.consecutive_fallbacks = 0
        self.solver.reset()
        self._keep_solver.reset()

    # -- for the reference generator --------------------------------------------------------

    def reference_point_set(
        self, z_prev: ArrayLike, z_prev2: ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """The set Z of (1d) on the next reference point z~(t+N), as ``{z : G z <= g}``.

        Our choice (docs/dmpc.md): the step from ``z_prev`` = z~(t+N-1) stays within the
        tightened speed polygon, ``g_k.(z - z_prev)/tau <= V_max - h_eps``, and the second
        difference ``(z - 2 z_prev + z_prev2)/tau^2`` -- the reference layer's feedforward
        acceleration -- stays within ``DMPC_ZACC_FRAC`` of the tightened input bound in the
        input polygon, leaving the rest for the layer's feedback and the MPC's correction.

        Parameters
        ----------
        z_prev, z_prev2 : array_like
            z~(t+N-1) and z~(t+N-2), (2,) each.
        """
        p0, p1 = np.asarray(z_prev, dtype=float).reshape(2).tolist()
        q0, q1 = np.asarray(z_prev2, dtype=float).reshape(2).tolist()
        if self._zset is None:
            tau = self.config.tau
            gv = half_directions(self.config.v_facets)
            gv = np.vstack([gv, -gv])
            ga = self._Gu_full
            a_ref = self.config.zacc_frac * self.a_max_tight
            G = np.vstack([gv, ga])
            G.setflags(write=False)  # handed out every step: shared, never changed
            c = [self.v_max_tight * tau] * len(gv) + [a_ref * tau * tau] * len(ga)
            self._zset = (G, [(a, b, ck, k < len(gv)) for k, ((a, b), ck) in
                              enumerate(zip(G.tolist(), c, strict=True))])
        G, rows = self._zset
        # The speed rows act on z_prev, the acceleration rows on 2 z_prev - z_prev2. Plain
        # floats: two dozen rows of two numbers cost less than the calls of an array product.
        d0, d1 = 2.0 * p0 - q0, 2.0 * p1 - q1
        return G, np.array([a * p0 + b * p1 + ck if speed else a * d0 + b * d1 + ck
                            for a, b, ck, speed in rows])
