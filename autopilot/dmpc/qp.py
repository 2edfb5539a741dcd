"""Solver layer of the tube MPC: one dense QP interface, three back ends.

Problem form (two-sided rows, as DAQP and ProxQP take them natively)::

    minimise 0.5 z'Hz + f'z   subject to   lo <= A z <= hi

Back ends, chosen by name (see :data:`SOLVER_NAMES` and the ``DMPC_SOLVER`` parameter):

* ``"daqp"`` -- DAQP's persistent :class:`daqp.Model`: set up once, then only ``f``, ``lo`` and
  ``hi`` are updated, so the factorisation of H and the working set carry over between steps.
* ``"proxsuite"`` -- ``proxsuite.proxqp.dense.QP`` kept between steps (allocated and
  preconditioned once) and ``update(g, l, u)``; each solve starts cold. Warm starting is an option
  (``warm_start=True``) but OFF: in proxsuite 0.8.0 both WARM_START_WITH_PREVIOUS_RESULT after
  ``update`` and WARM_START with the previous (x, y, z) return the *previous* solution after 0
  iterations with status SOLVED (tests/unit/test_dmpc_mpc.py checks the default against cold
  solves). When it is on, it is switched on only after a first solve: 0.8.0 segfaults when
  WARM_START_WITH_PREVIOUS_RESULT is set before any solve.
* ``"qpsolvers:<name>"`` -- ``qpsolvers.solve_problem`` with solver ``<name>`` (stateless).
* ``"exact2d"`` -- :class:`PlanarSolver`, exact and in numpy, for two unknowns only: the
  reference layer's waypoint QP (its default, ``DMPC_WP_SOLVER``), not the tube MPC.

No solve raises and none returns a non-finite solution: bad data, solver exceptions, failed or
infeasible solves and solutions that violate the constraints all come back as a
:class:`QPResult` with ``solution=None`` and a non-OPTIMAL status. ``solve_time_s`` is measured
with the clock passed in (``time.perf_counter`` by default: this module is the measuring
instrument, the only place in the package that reads a clock).
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

from autopilot.dmpc.model import FloatArray

Clock = Callable[[], float]

DAQP_INF = 1e30  # DAQP reads bounds beyond this as infinite
FEAS_TOL = 1e-5  # accepted constraint violation of a returned solution (scaled by 1 + |bound|)


class SolveStatus(enum.Enum):
    """Outcome of a QP solve (first three) or of a tube MPC step (all)."""

    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    FAILED = "failed"
    FALLBACK_SHIFTED = "fallback_shifted"
    """The previous plan shifted by one step, the last input repeated, x^ propagated."""
    FALLBACK_REFERENCE = "fallback_reference"
    """No plan left: the reference input with the tube feedback, clipped to the input set."""
    FALLBACK_HOLD = "fallback_hold"
    """Nothing finite to use: zero acceleration (hold speed and course)."""


@dataclass(frozen=True, slots=True)
class QPProblem:
    """``min 0.5 z'Hz + f'z  s.t.  lo <= A z <= hi`` (``lo`` may hold -inf, ``hi`` +inf)."""

    H: FloatArray
    f: FloatArray
    A: FloatArray
    lo: FloatArray
    hi: FloatArray

    @property
    def n(self) -> int:
        return int(self.H.shape[0])

    @property
    def m(self) -> int:
        return int(self.A.shape[0])

    def is_finite(self) -> bool:
        """Data usable at all: H, f, A finite and no NaN bound (infinite bounds are fine)."""
        return bool(np.isfinite(self.H).all() and np.isfinite(self.A).all()
                    and self.is_finite_vectors())

    def is_finite_vectors(self) -> bool:
        """:meth:`is_finite` for f and the bounds only (H and A known to be finite)."""
        # One sum catches NaN or inf anywhere in f (inf - inf is NaN too); lo <= hi everywhere
        # (any comparison with a NaN is False) clears both bounds at once in nearly every
        # solve, else they are looked at one by one (an infeasible lo > hi is not bad data).
        return bool(math.isfinite(self.f.sum()) and (
            bool((self.lo <= self.hi).all())
            or not (np.isnan(self.lo).any() or np.isnan(self.hi).any())))

    def violation(self, z: FloatArray) -> float:
        """Largest scaled constraint violation of ``z``."""
        if self.m == 0:
            return 0.0
        az = self.A @ z
        if not math.isfinite(az.sum()):
            return math.inf
        with np.errstate(invalid="ignore"):
            # An infinite bound gives NaN (inf/inf) here, which fmax passes over.
            v = np.fmax((az - self.hi) / (1.0 + np.abs(self.hi)),
                        (self.lo - az) / (1.0 + np.abs(self.lo)))
        return float(np.fmax.reduce(v, initial=0.0))

    def is_feasible(self, z: FloatArray, tol: float) -> bool:
        """``violation(z) <= tol``, cheaper: a row's scaled violation is at most its plain one
        (the scale ``1 + |bound|`` is at least 1), so the plain check settles most calls."""
        if self.m == 0:
            return True
        az = self.A @ z
        d = az - self.hi
        np.maximum(d, self.lo - az, out=d)
        if float(d.max()) <= tol:  # False for a NaN anywhere (then violation() says inf)
            return True
        return self.violation(z) <= tol


@dataclass(frozen=True, slots=True)
class QPResult:
    """Frozen outcome of one solve.

    Attributes
    ----------
    status : SolveStatus
        OPTIMAL, INFEASIBLE or FAILED.
    solution : ndarray or None
        The minimiser, finite, when OPTIMAL; else None.
    objective : float or None
        ``0.5 z'Hz + f'z`` at the solution.
    solve_time_s : float
        Wall time of the call (update + solve), by the injected clock.
    iterations : int or None
        Solver iterations, when the back end reports them.
    active : tuple of int
        Rows of ``A`` whose multiplier is non-zero (active constraints).
    solver : str
        Back-end name.
    message : str
        Raw solver status, for logs.
    """

    status: SolveStatus
    solution: FloatArray | None
    objective: float | None
    solve_time_s: float
    iterations: int | None
    active: tuple[int, ...]
    solver: str
    message: str = ""


class QPSolver(Protocol):
    """What the MPC needs of a back end."""

    name: str

    def solve(self, problem: QPProblem) -> QPResult: ...

    def reset(self) -> None: ...


def _finish(
    problem: QPProblem, name: str, t0: float, clock: Clock, ok: bool, infeasible: bool,
    x: Any, iterations: int | None, lam: Any, message: str,
) -> QPResult:
    """Common checks: a solution must be finite and feasible to count as OPTIMAL."""
    dt = clock() - t0
    if ok and x is not None:
        z = np.asarray(x, dtype=float).reshape(-1)
        if (z.shape == (problem.n,) and math.isfinite(z.sum())
                and problem.is_feasible(z, FEAS_TOL)):
            active: tuple[int, ...] = ()
            if lam is not None:
                la = np.abs(np.asarray(lam, dtype=float).reshape(-1))
                if la.shape == (problem.m,):
                    scale = 1e-9 * max(1.0, float(la.max(initial=0.0)))
                    active = tuple(np.flatnonzero(la > scale).tolist())
            obj = float(0.5 * (z @ (problem.H @ z)) + problem.f @ z)
            return QPResult(SolveStatus.OPTIMAL, z, obj, dt, iterations, active, name, message)
        message += " (solution rejected: non-finite or infeasible)"
        infeasible = False
    status = SolveStatus.INFEASIBLE if infeasible else SolveStatus.FAILED
    return QPResult(status, None, None, dt, iterations, (), name, message)


def _bad_data(problem: QPProblem, name: str, t0: float, clock: Clock) -> QPResult:
    return QPResult(SolveStatus.FAILED, None, None, clock() - t0, None, (), name,
                    "non-finite problem data")


@dataclass
class DaqpSolver:
    """Persistent DAQP workspace (``daqp.Model``): setup once, then update f and bounds.

    With ``persistent=False`` every solve is one ``daqp.solve`` call and nothing is kept: for
    QPs whose rows change from one solve to the next (the waypoint QPs with a DAQP back end,
    the tube MPC's keep-out rows), where setting up a workspace to compare and keep cost ~9x
    the solve (48 against 5 us for three unknowns and 20 rows, measured)."""

    clock: Clock = time.perf_counter
    settings: dict[str, float] = field(default_factory=dict)
    name: str = "daqp"
    persistent: bool = True

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Drop the workspace; the next solve sets it up afresh."""
        self._model: Any = None
        # Persistent buffers handed to DAQP, refilled in place (never freed under it).
        self._H: FloatArray | None = None
        self._A: FloatArray | None = None
        self._f: FloatArray | None = None
        self._bu: FloatArray | None = None
        self._bl: FloatArray | None = None
        self._src: tuple[object, object] = (None, None)
        """``(H, A)`` of the set-up when both were read-only (the MPC's own), else Nones:
        the same objects again need neither comparing nor checking."""

    def _same_structure(self, p: QPProblem) -> bool:
        if self._model is None or self._H is None or self._A is None:
            return False
        if p.H is self._src[0] and p.A is self._src[1]:
            return True  # the very read-only arrays of the set-up: unchanged
        return (self._H.shape == p.H.shape and self._A.shape == p.A.shape
                and np.array_equal(self._H, p.H) and np.array_equal(self._A, p.A))

    def solve(self, problem: QPProblem) -> QPResult:
        import daqp

        t0 = self.clock()
        known = problem.H is self._src[0] and problem.A is self._src[1]
        if not (problem.is_finite_vectors() if known else problem.is_finite()):
            return _bad_data(problem, self.name, t0, self.clock)
        if not self.persistent:
            return self._solve_once(daqp, problem, t0)
        try:
            if self._same_structure(problem):
                assert self._f is not None and self._bu is not None and self._bl is not None
                np.copyto(self._f, problem.f)
                # Clipped into the buffers DAQP holds (ufuncs: np.clip's wrapper costs more).
                np.minimum(np.maximum(problem.hi, -DAQP_INF, out=self._bu), DAQP_INF,
                           out=self._bu)
                np.minimum(np.maximum(problem.lo, -DAQP_INF, out=self._bl), DAQP_INF,
                           out=self._bl)
                flag = self._model.update(f=self._f, bupper=self._bu, blower=self._bl)
            else:
                bu = np.clip(problem.hi, -DAQP_INF, DAQP_INF)
                bl = np.clip(problem.lo, -DAQP_INF, DAQP_INF)
                self._H = np.ascontiguousarray(problem.H, dtype=float).copy()
                self._A = np.ascontiguousarray(problem.A, dtype=float).copy()
                self._f = np.ascontiguousarray(problem.f, dtype=float).copy()
                self._bu = np.ascontiguousarray(bu, dtype=float).copy()
                self._bl = np.ascontiguousarray(bl, dtype=float).copy()
                self._model = daqp.Model()
                if self.settings:
                    self._model.settings = dict(self.settings)
                flag, _ = self._model.setup(self._H, self._f, self._A, self._bu, self._bl,
                                            np.zeros(problem.m, dtype=np.int32))
                ro = not (problem.H.flags.writeable or problem.A.flags.writeable)
                self._src = (problem.H, problem.A) if ro else (None, None)
            if flag < 0:
                self.reset()
                return _finish(problem, self.name, t0, self.clock, False, False, None, None,
                               None, f"daqp setup/update exitflag {flag}")
            x, _, exitflag, info = self._model.solve()
        except Exception as exc:  # a back end must never take the controller down
            self.reset()
            return _finish(problem, self.name, t0, self.clock, False, False, None, None, None,
                           f"daqp raised {exc!r}")
        ok = exitflag in (1, 2)
        if not ok:
            # The working set of a failed solve is no warm start for the next one.
            self.reset()
        return _finish(problem, self.name, t0, self.clock, ok, exitflag == -1, x,
                       int(info.get("iterations", -1)), info.get("lam"),
                       f"daqp exitflag {exitflag}")


    def _solve_once(self, daqp: Any, problem: QPProblem, t0: float) -> QPResult:
        try:
            bu = np.minimum(np.maximum(problem.hi, -DAQP_INF), DAQP_INF)
            bl = np.minimum(np.maximum(problem.lo, -DAQP_INF), DAQP_INF)
            # Writable C buffers, as DAQP's Cython wants (the MPC's H and A are read-only).
            x, _, exitflag, info = daqp.solve(
                np.require(problem.H, np.float64, ("C", "W")),
                np.require(problem.f, np.float64, ("C", "W")),
                np.require(problem.A, np.float64, ("C", "W")), bu, bl,
                np.zeros(problem.m, dtype=np.int32), **self.settings)
        except Exception as exc:  # a back end must never take the controller down
            return _finish(problem, self.name, t0, self.clock, False, False, None, None, None,
                           f"daqp raised {exc!r}")
        return _finish(problem, self.name, t0, self.clock, exitflag in (1, 2), exitflag == -1,
                       x, int(info.get("iterations", -1)), info.get("lam"),
                       f"daqp exitflag {exitflag}")


@dataclass
class ProxsuiteSolver:
    """Persistent ``proxsuite.proxqp.dense.QP``: init once, then ``update(g, l, u)``, cold solve."""

    clock: Clock = time.perf_counter
    eps_abs: float = 1e-9
    # Outer iterations. An infeasible problem is seldom detected as such by ProxQP and runs to
    # the limit: 300 bounds that at ~40 ms here, while feasible solves need ~10.
    max_iter: int = 300
    warm_start: bool = False  # broken in proxsuite 0.8.0, see the module docstring
    name: str = "proxsuite"

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Drop the solver object; the next solve initialises a new one (cold)."""
        self._qp: Any = None
        self._H: FloatArray | None = None
        self._A: FloatArray | None = None

    def solve(self, problem: QPProblem) -> QPResult:
        import proxsuite

        px = proxsuite.proxqp
        t0 = self.clock()
        if not problem.is_finite():
            return _bad_data(problem, self.name, t0, self.clock)
        try:
            same = (self._qp is not None and self._H is not None and self._A is not None
                    and self._H.shape == problem.H.shape and self._A.shape == problem.A.shape
                    and np.array_equal(self._H, problem.H) and np.array_equal(self._A, problem.A))
            if same:
                self._qp.update(g=problem.f, l=problem.lo, u=problem.hi)
            else:
                qp = px.dense.QP(problem.n, 0, problem.m)
                qp.settings.eps_abs = self.eps_abs
                qp.settings.eps_rel = 0.0
                qp.settings.max_iter = self.max_iter
                qp.settings.verbose = False
                qp.init(problem.H, problem.f, None, None, problem.A, problem.lo, problem.hi)
                self._qp, self._H, self._A = qp, problem.H.copy(), problem.A.copy()
            self._qp.solve()
            if self.warm_start:
                # Only now, after a first solve, is this safe (0.8.0 segfaults otherwise).
                self._qp.settings.initial_guess = px.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            res = self._qp.results
            st = res.info.status
        except Exception as exc:
            self.reset()
            return _finish(problem, self.name, t0, self.clock, False, False, None, None, None,
                           f"proxsuite raised {exc!r}")
        ok = st == px.QPSolverOutput.PROXQP_SOLVED
        infeasible = st in (px.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE,
                            px.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
        x = np.array(res.x) if ok else None
        lam = np.array(res.z) if ok else None
        iters = int(res.info.iter)
        if not ok:
            self.reset()
        return _finish(problem, self.name, t0, self.clock, ok, infeasible, x, iters, lam,
                       f"proxsuite {st.name}")


@dataclass
class QpsolversSolver:
    """``qpsolvers.solve_problem`` with a named solver; rows become one-sided ``G z <= h``."""

    solver: str = "daqp"
    clock: Clock = time.perf_counter
    settings: dict[str, Any] = field(default_factory=dict)
    name: str = ""

    def __post_init__(self) -> None:
        if not self.name:
            self.name = f"qpsolvers:{self.solver}"

    def reset(self) -> None:
        """Stateless: nothing to drop."""

    def solve(self, problem: QPProblem) -> QPResult:
        import qpsolvers

        t0 = self.clock()
        if not problem.is_finite():
            return _bad_data(problem, self.name, t0, self.clock)
        up = np.flatnonzero(np.isfinite(problem.hi))
        dn = np.flatnonzero(np.isfinite(problem.lo))
        G = np.vstack([problem.A[up], -problem.A[dn]])
        h = np.concatenate([problem.hi[up], -problem.lo[dn]])
        try:
            # A copy of H: some back ends (daqp's Cython one) want writable buffers, and the
            # MPC's H is read-only.
            qpp = qpsolvers.Problem(np.array(problem.H), problem.f, G, h)
            sol = qpsolvers.solve_problem(qpp, solver=self.solver, **self.settings)
        except Exception as exc:
            return _finish(problem, self.name, t0, self.clock, False, False, None, None, None,
                           f"qpsolvers raised {exc!r}")
        ok = bool(sol.found) and sol.x is not None
        lam = None
        if ok and sol.z is not None and len(sol.z) == len(h):
            lam = np.zeros(problem.m)
            z = np.asarray(sol.z, dtype=float)
            np.add.at(lam, up, z[: len(up)])
            np.add.at(lam, dn, -z[len(up):])
        iters = None
        info = sol.extras.get("info") if isinstance(sol.extras, dict) else None
        if info is not None and hasattr(info, "iter"):
            iters = int(info.iter)
        elif isinstance(sol.extras, dict) and "iterations" in sol.extras:
            iters = int(sol.extras["iterations"])
        # qpsolvers reports infeasibility only as found=False: call it INFEASIBLE then.
        return _finish(problem, self.name, t0, self.clock, ok, not ok, sol.x, iters, lam,
                       f"qpsolvers:{self.solver} found={sol.found}")


PLANAR_TOL = 1e-9  # feasibility tolerance of the exact planar solver (scaled by 1 + |bound|)


@dataclass
class PlanarSolver:
    """Exact solver for QPs in two unknowns (the reference layer's waypoint QP).

    Seidel's incremental method for a strictly convex cost (an LP-type problem): take the rows
    one by one, keeping the optimum ``z_k`` of the first ``k``. When row ``k + 1`` holds at
    ``z_k``, ``z_{k+1} = z_k``. When it does not, the new optimum lies on its line (the segment
    from ``z_k`` to it crosses the line, and the cost is convex), so it is the minimiser of the
    cost on that line within the first ``k`` rows: on the line the cost is a parabola in the
    arc parameter ``t`` with its vertex at the projection of the unconstrained minimiser ``u``
    in the metric of ``P``, the earlier rows cut the line to an interval ``[t_lo, t_hi]``, and
    the minimiser is the vertex clamped into it (a vertex of two rows when clamped). An empty
    interval means no point meets the first ``k + 1`` rows: INFEASIBLE.

    Plain floats: for the 10 to 40 rows of the waypoint QP numpy's per-call overhead costs more
    than the arithmetic, and a row that holds costs four multiplications. Exact up to rounding
    (rows are taken as met within ``PLANAR_TOL (1 + |h|)``); checked against DAQP and proxsuite
    on random and hand-made problems in ``tests/unit/test_dmpc_planar.py``. Stateless.
    """

    clock: Clock = time.perf_counter
    name: str = "exact2d"

    def reset(self) -> None:
        """Stateless: nothing to drop."""

    def _fail(self, t0: float, status: SolveStatus, message: str) -> QPResult:
        return QPResult(status, None, None, self.clock() - t0, 0, (), self.name, message)

    def solve(self, problem: QPProblem) -> QPResult:
        t0 = self.clock()
        if problem.H.shape != (2, 2) or problem.A.ndim != 2 or problem.A.shape[1] != 2:
            return self._fail(t0, SolveStatus.FAILED, "exact2d: want two unknowns")
        (p00, p01a), (p10, p11) = problem.H.tolist()
        f0, f1 = problem.f.tolist()
        # One-sided rows g . z <= h with the row of A they came from.
        rows: list[tuple[float, float, float, int]]
        if bool(np.isneginf(problem.lo).all()):  # the waypoint QP's form: G z <= h
            rows = [(a0, a1, hh, k) for k, ((a0, a1), hh) in enumerate(
                zip(problem.A.tolist(), problem.hi.tolist(), strict=True))]
        else:
            rows = []
            for k, ((a0, a1), lo, hi) in enumerate(zip(
                    problem.A.tolist(), problem.lo.tolist(), problem.hi.tolist(), strict=True)):
                if math.isnan(lo) or math.isnan(hi):
                    return self._fail(t0, SolveStatus.FAILED, "non-finite problem data")
                if hi < math.inf:
                    rows.append((a0, a1, hi, k))
                if lo > -math.inf:
                    rows.append((-a0, -a1, -lo, k))
        return self.result(self.add_rows(self.begin((p00, 0.5 * (p01a + p10), p11), (f0, f1)),
                                         rows), t0)

    def solve_rows(self, H: tuple[float, float, float], f: tuple[float, float],
                   rows: Sequence[tuple[float, float, float, int]]) -> QPResult:
        """:meth:`solve` for data in plain floats: ``H = (p00, p01, p11)``, rows ``(g0, g1, h,
        k)`` meaning ``g . z <= h``, ``k`` the index reported in ``active``. No arrays are
        built (the waypoint QP's hot path); the same method underneath."""
        t0 = self.clock()
        return self.result(self.add_rows(self.begin(H, f), rows), t0)

    def begin(self, H: tuple[float, float, float], f: tuple[float, float]) -> PlanarState:
        """The optimum with no rows yet (the unconstrained minimiser), for :meth:`add_rows`."""
        p00, p01, p11 = H
        f0, f1 = f
        if not math.isfinite(p00 + p01 + p11 + f0 + f1):
            return PlanarState.failed(SolveStatus.FAILED, "non-finite problem data")
        det = p00 * p11 - p01 * p01
        if not (p00 > 0.0 and det > 1e-12 * p00 * p11):
            return PlanarState.failed(SolveStatus.FAILED,
                                      f"exact2d: H not positive definite (det {det:.3g})")
        i00, i01, i11 = p11 / det, -p01 / det, p00 / det  # P^-1
        u0, u1 = -(i00 * f0 + i01 * f1), -(i01 * f0 + i11 * f1)
        return PlanarState((p00, p01, p11, f0, f1, i00, i01, i11, u0, u1), u0, u1, -1, -1,
                           (), None, "")

    def add_rows(self, st: PlanarState, new: Sequence[tuple[float, float, float, int]]
                 ) -> PlanarState:
        """Seidel's method continued from ``st`` (the optimum of its rows) with the rows
        ``new``: the optimum of all of them, exactly as if solved afresh in that order (the
        method's state after a prefix of the rows is that prefix's optimum). So a step's
        several QPs sharing their first rows (the slices of the turn look-ahead) solve those
        once. ``st`` is not changed."""
        if st.status is not None:
            return st
        _, _, _, _, _, i00, i01, i11, u0, u1 = st.data
        rows = st.rows + tuple(new)
        z0, z1, line, clamp = st.z0, st.z1, st.line, st.clamp
        # Tolerances are computed where used: a row is met within PLANAR_TOL (1 + |h|), and
        # a row is parallel to another within 1e-12 of their norms. (Each is used about once;
        # lists of them cost more than they save.)
        for k in range(len(st.rows), len(rows)):
            g0, g1, hk, _ = rows[k]
            r = g0 * z0 + g1 * z1 - hk
            if -math.inf < r < math.inf and r <= PLANAR_TOL * (1.0 + abs(hk)):
                continue
            # With z finite, a NaN or infinity anywhere in the row makes r NaN or infinite.
            if not math.isfinite(r):
                return PlanarState.failed(SolveStatus.FAILED, "non-finite problem data")
            # The optimum moves onto line k: project u onto it, clamp by rows 0..k-1.
            w0, w1 = i00 * g0 + i01 * g1, i01 * g0 + i11 * g1  # P^-1 g
            gpg = g0 * w0 + g1 * w1
            if not gpg > 0.0:  # a zero row violated: 0 <= h < 0
                return PlanarState.failed(SolveStatus.INFEASIBLE, "exact2d: zero row violated")
            lam = (g0 * u0 + g1 * u1 - hk) / gpg
            c0, c1 = u0 - lam * w0, u1 - lam * w1
            d0, d1 = -g1, g0  # along line k
            eps = 1e-12 * math.hypot(g0, g1)
            t_lo, t_hi, j_lo, j_hi = -math.inf, math.inf, -1, -1
            for j in range(k):
                a0, a1, hj, _ = rows[j]
                a = a0 * d0 + a1 * d1
                b = hj - (a0 * c0 + a1 * c1) + PLANAR_TOL * (1.0 + abs(hj))
                lim = eps * (abs(a0) + abs(a1))
                if -lim <= a <= lim:
                    if b < 0.0:  # parallel to line k and excluding it
                        return PlanarState.failed(SolveStatus.INFEASIBLE,
                                                  "exact2d: no feasible point")
                elif a > 0.0:  # a t <= b
                    if b / a < t_hi:
                        t_hi, j_hi = b / a, j
                elif b / a > t_lo:  # a < 0: t >= b / a
                    t_lo, j_lo = b / a, j
            if t_lo > t_hi:
                return PlanarState.failed(SolveStatus.INFEASIBLE, "exact2d: no feasible point")
            line = k
            if t_lo <= 0.0 <= t_hi:
                z0, z1, clamp = c0, c1, -1
                continue
            # Clamped: the vertex of rows k and j (exact, not the tolerance-widened bound).
            j = j_lo if t_lo > 0.0 else j_hi
            a0, a1, hj, _ = rows[j]
            dd = g0 * a1 - g1 * a0
            z0, z1, clamp = (hk * a1 - hj * g1) / dd, (g0 * hj - a0 * hk) / dd, j
        return PlanarState(st.data, z0, z1, line, clamp, rows, None, "")

    def solve_soft(self, H: tuple[float, float, float], f: tuple[float, float],
                   hard: Sequence[tuple[float, float, float]],
                   soft: Sequence[tuple[float, float, float]], weight: float
                   ) -> tuple[float, float, float] | None:
        """``min 1/2 z'Hz + f'z + 1/2 weight s^2`` over ``(z, s)``, rows ``hard`` (``g . z <=
        h``, as ``(g0, g1, h)``) and ``soft`` (``g . z <= h + s``), ``s >= 0``: one slack shared
        by the soft rows (the waypoint QP's soft look-ahead). Returns ``(z0, z1, s)``, or None
        when no point meets the hard rows (or the data are not finite / H not definite).

        Exact, by Seidel's method one dimension up: take the rows (``s >= 0`` first) one by
        one, keeping the optimum of those taken; a row that the optimum breaks holds with
        equality at the next one (the cost is strictly convex), so that is the optimum on the
        row's plane within the earlier rows, a QP in two unknowns for :meth:`add_rows`:
        - a hard row ``g . z = h``: ``z = c + t d`` along its line, ``(t, s)`` free, the cost
          ``1/2 (d'Hd) t^2 + d'(Hc + f) t + 1/2 weight s^2``;
        - a soft row: ``s = g . z - h``, ``z`` free, the cost
          ``1/2 z'(H + weight g g')z + (f - weight h g)'z``.

        Plain floats, as :meth:`add_rows`: three unknowns and 10 to 40 rows cost DAQP through
        arrays several times the arithmetic (checked against DAQP in
        ``tests/unit/test_dmpc_planar.py``)."""
        p00, p01, p11 = H
        f0, f1 = f
        if not (math.isfinite(weight) and weight > 0.0):
            return None
        st0 = self.begin(H, f)
        if st0.status is not None:
            return None
        _, _, _, _, _, _, _, _, u0, u1 = st0.data
        # Rows (a0, a1, a_s, b): a0 z0 + a1 z1 + a_s s <= b; a_s is 0 (hard) or -1 (soft).
        rows: list[tuple[float, float, float, float]] = [(0.0, 0.0, -1.0, 0.0)]
        rows += [(g0, g1, 0.0, hv) for g0, g1, hv in hard]
        rows += [(g0, g1, -1.0, hv) for g0, g1, hv in soft]
        x0, x1, xs = u0, u1, 0.0  # the unconstrained optimum: s = 0
        for k in range(1, len(rows)):
            g0, g1, gs, hk = rows[k]
            r = g0 * x0 + g1 * x1 + gs * xs - hk
            if -math.inf < r < math.inf and r <= PLANAR_TOL * (1.0 + abs(hk)):
                continue
            if not math.isfinite(r):
                return None
            sub: list[tuple[float, float, float, int]] = []
            if gs == 0.0:  # on the line g . z = h; unknowns (t, s)
                nn = g0 * g0 + g1 * g1
                if not nn > 0.0:
                    return None  # a zero row violated: 0 <= h < 0
                n = math.sqrt(nn)
                d0, d1 = -g1 / n, g0 / n
                c0, c1 = g0 * hk / nn, g1 * hk / nn
                hd0, hd1 = p00 * d0 + p01 * d1, p01 * d0 + p11 * d1
                H2 = (d0 * hd0 + d1 * hd1, 0.0, weight)
                f2 = (d0 * (p00 * c0 + p01 * c1 + f0) + d1 * (p01 * c0 + p11 * c1 + f1), 0.0)
                for j in range(k):
                    a0, a1, a_s, b = rows[j]
                    sub.append((a0 * d0 + a1 * d1, a_s, b - (a0 * c0 + a1 * c1), j))
                y = self.point(self.add_rows(self.begin(H2, f2), sub))
                if y is None:
                    return None
                x0, x1, xs = c0 + y[0] * d0, c1 + y[0] * d1, y[1]
            else:  # soft: s = g . z - h; unknowns z
                H2 = (p00 + weight * g0 * g0, p01 + weight * g0 * g1, p11 + weight * g1 * g1)
                f2 = (f0 - weight * hk * g0, f1 - weight * hk * g1)
                for j in range(k):
                    a0, a1, a_s, b = rows[j]
                    sub.append((a0 + a_s * g0, a1 + a_s * g1, b + a_s * hk, j))
                y = self.point(self.add_rows(self.begin(H2, f2), sub))
                if y is None:
                    return None
                x0, x1 = y
                xs = g0 * x0 + g1 * x1 - hk
        return x0, x1, max(0.0, xs)

    def point(self, st: PlanarState) -> tuple[float, float] | None:
        """The optimum of a state, or None (infeasible, failed, non-finite): :meth:`result`
        without its bookkeeping (multipliers, objective), for callers that want the point."""
        if st.status is not None or not (math.isfinite(st.z0) and math.isfinite(st.z1)):
            return None
        return st.z0, st.z1

    def result(self, st: PlanarState, t0: float) -> QPResult:
        """The :class:`QPResult` of a state (``t0``: when the solve began, by ``clock``)."""
        if st.status is not None:
            return self._fail(t0, st.status, st.message)
        p00, p01, p11, f0, f1 = st.data[:5]
        z0, z1, line, clamp, rows = st.z0, st.z1, st.line, st.clamp, st.rows
        act: tuple[tuple[int, float], ...] = ()
        e0, e1 = -(p00 * z0 + p01 * z1 + f0), -(p01 * z0 + p11 * z1 + f1)  # = sum lam g
        if line >= 0 and clamp >= 0:
            g0, g1, _, kl = rows[line]
            a0, a1, _, kc = rows[clamp]
            dd = g0 * a1 - g1 * a0
            act = ((kl, (e0 * a1 - e1 * a0) / dd), (kc, (g0 * e1 - g1 * e0) / dd))
        elif line >= 0:
            g0, g1, _, kl = rows[line]
            act = ((kl, (e0 * g0 + e1 * g1) / (g0 * g0 + g1 * g1)),)
        if not (math.isfinite(z0) and math.isfinite(z1)):
            return self._fail(t0, SolveStatus.FAILED, "exact2d: non-finite solution")
        obj = 0.5 * (p00 * z0 * z0 + 2.0 * p01 * z0 * z1 + p11 * z1 * z1) + f0 * z0 + f1 * z1
        # Rows of A with a positive multiplier (a two-sided row appears once).
        active = tuple(sorted({k for k, la in act if la > 0.0}))
        return QPResult(SolveStatus.OPTIMAL, np.array([z0, z1]), obj, self.clock() - t0,
                        len(act), active, self.name, "optimal")


class PlanarState(NamedTuple):
    """:class:`PlanarSolver`'s state after some rows: their optimum and the rows taken (a
    named tuple: made for every QP of a step, and cheap so)."""

    data: tuple[float, ...]
    """``(p00, p01, p11, f0, f1, P^-1 entries i00, i01, i11, unconstrained u0, u1)``."""
    z0: float
    z1: float
    line: int
    """Row the optimum lies on (-1: none)."""
    clamp: int
    """Second row through the optimum, a vertex (-1: none)."""
    rows: tuple[tuple[float, float, float, int], ...]
    status: SolveStatus | None
    """None while solvable; INFEASIBLE or FAILED once not (later rows change nothing)."""
    message: str

    @staticmethod
    def failed(status: SolveStatus, message: str) -> PlanarState:
        return PlanarState((), math.nan, math.nan, -1, -1, (), status, message)


SOLVER_NAMES: dict[int, str] = {
    0: "daqp",
    1: "proxsuite",
    2: "qpsolvers:daqp",
    3: "qpsolvers:proxqp",
}
"""``DMPC_SOLVER`` parameter value -> back-end name."""


def make_solver(name: str, clock: Clock = time.perf_counter, *,
                persistent: bool = True) -> QPSolver:
    """Back end by name: ``"daqp"``, ``"proxsuite"``, ``"qpsolvers:<solver>"`` or ``"exact2d"``
    (:class:`PlanarSolver`, two unknowns only: the reference layer's waypoint QP).

    Tolerances are set tight (1e-9) so that every back end agrees to 1e-6 on the solution.
    ``persistent=False``: for QPs whose rows change every solve, DAQP without a workspace
    (:class:`DaqpSolver`); the other back ends are the same either way.
    """
    if name == "daqp":
        return DaqpSolver(clock=clock, persistent=persistent)
    if name == "proxsuite":
        return ProxsuiteSolver(clock=clock)
    if name == "exact2d":
        return PlanarSolver(clock=clock)
    if name.startswith("qpsolvers:"):
        sub = name.split(":", 1)[1]
        settings: dict[str, Any] = {}
        if sub == "proxqp":
            settings = {"eps_abs": 1e-9, "eps_rel": 0.0, "max_iter": 300}
        return QpsolversSolver(solver=sub, clock=clock, settings=settings)
    raise ValueError(f"unknown QP solver {name!r}; want one of {sorted(SOLVER_NAMES.values())}")
