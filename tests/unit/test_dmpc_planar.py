"""The exact two-variable QP solver of the reference layer (``exact2d``, qp.PlanarSolver).

Checked against DAQP and proxsuite (general QP solvers, through the same QPProblem) on many
random problems, on hand-made geometry with known answers, and through the reference layer:
the waypoint step gives the same points with it as with DAQP.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.dmpc.geometry import performance_region
from autopilot.dmpc.planner import DmpcPlanner
from autopilot.dmpc.qp import PlanarSolver, QPProblem, SolveStatus, make_solver
from autopilot.dmpc.reference import (
    SOLVERS,
    WaypointConfig,
    WaypointGenerator,
    WaypointStatus,
    _needed,
    paper_formation,
)
from autopilot.msg.dmpc import Obstacle

INF = math.inf


def _problem(P, f, G, h, lo=None) -> QPProblem:
    G = np.asarray(G, dtype=float)
    h = np.asarray(h, dtype=float)
    lo = np.full(h.shape, -INF) if lo is None else np.asarray(lo, dtype=float)
    return QPProblem(np.asarray(P, dtype=float), np.asarray(f, dtype=float), G, lo, h)


def _random_problem(rng: np.random.Generator, feasible: bool) -> QPProblem:
    """A random strictly convex QP in two unknowns; ``feasible``: a known point meets every
    row (some rows two-sided)."""
    m = int(rng.integers(1, 40))
    L = rng.normal(size=(2, 2))
    P = L @ L.T + rng.uniform(0.01, 2.0) * np.eye(2)
    f = rng.normal(size=2) * rng.choice([1.0, 30.0, 300.0])
    G = rng.normal(size=(m, 2)) * rng.uniform(0.1, 10.0, size=(m, 1))
    if feasible:
        x0 = rng.normal(size=2) * 20.0
        h = G @ x0 + rng.exponential(5.0, size=m)
        lo = np.where(rng.random(m) < 0.2, G @ x0 - rng.exponential(5.0, size=m), -INF)
        return _problem(P, f, G, h, lo)
    return _problem(P, f, G, rng.normal(size=m) * 10.0)


@pytest.mark.parametrize("reference", ["daqp", "proxsuite"])
def test_same_optimum_as_a_general_qp_solver_on_random_problems(reference: str) -> None:
    rng = np.random.default_rng(7)
    ours, ref = PlanarSolver(), make_solver(reference)
    n = 1500 if reference == "daqp" else 400
    optimal = infeasible = 0
    for k in range(n):
        prob = _random_problem(rng, feasible=k % 2 == 0)
        a = ours.solve(prob)
        b = make_solver(reference).solve(prob) if reference == "daqp" else ref.solve(prob)
        if k % 2 == 0:  # a feasible point exists: we must find the optimum
            assert a.status is SolveStatus.OPTIMAL, (k, a.message)
        if a.status is not SolveStatus.OPTIMAL:
            infeasible += 1
            assert a.status is SolveStatus.INFEASIBLE and a.solution is None
        if reference == "daqp":  # an exact active-set method: the same verdict every time
            assert (a.status is SolveStatus.OPTIMAL) == (b.status is SolveStatus.OPTIMAL), (
                k, a.message, b.message)
        elif b.status is not SolveStatus.OPTIMAL:
            # ProxQP (ADMM-type) calls a few feasible random problems infeasible at its
            # tolerances; those are checked against DAQP above.
            continue
        if b.status is SolveStatus.OPTIMAL:
            optimal += 1
            assert a.status is SolveStatus.OPTIMAL, (k, a.message)
            assert a.solution is not None and b.solution is not None
            scale = 1.0 + float(np.max(np.abs(b.solution)))
            assert np.max(np.abs(a.solution - b.solution)) <= 1e-7 * scale, (k, a.message)
            assert prob.violation(a.solution) <= 1e-9
            assert a.objective is not None and b.objective is not None
            # (A solver within its tolerance of a row can come in a little cheaper.)
            assert a.objective <= b.objective + 1e-7 * (1.0 + abs(b.objective))
    # Both kinds were exercised.
    assert optimal > n // 3 and infeasible > n // 20


def test_hand_made_geometry() -> None:
    s = PlanarSolver()
    box = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    ones = np.ones(4)
    # Minimiser inside: the unconstrained point, nothing active.
    r = s.solve(_problem(np.eye(2), [-0.5, 0.25], box, ones))
    assert r.status is SolveStatus.OPTIMAL and np.allclose(r.solution, [0.5, -0.25])
    assert r.active == ()
    # Beyond one edge: its projection, that edge active.
    r = s.solve(_problem(np.eye(2), [-3.0, -0.5], box, ones))
    assert np.allclose(r.solution, [1.0, 0.5]) and r.active == (0,)
    # Beyond a corner: the vertex, both edges active.
    r = s.solve(_problem(np.eye(2), [-3.0, -3.0], box, ones))
    assert np.allclose(r.solution, [1.0, 1.0]) and r.active == (0, 1)
    # The projection is in the metric of P, not Euclidean: min (z0-1)^2/2 + 100 (z1-1)^2/2
    # on z0 + z1 <= 0 moves mostly along z0.
    P = np.diag([1.0, 100.0])
    r = s.solve(_problem(P, -P @ np.ones(2), [[1.0, 1.0]], [0.0]))
    lam = 2.0 / (1.0 + 0.01)
    assert np.allclose(r.solution, [1.0 - lam, 1.0 - lam / 100.0], atol=1e-12)
    # Three lines through the optimum (degenerate vertex).
    G = np.vstack([box, [[1.0, 1.0]]])
    r = s.solve(_problem(np.eye(2), [-3.0, -3.0], G, [1.0, 1.0, 1.0, 1.0, 2.0]))
    assert np.allclose(r.solution, [1.0, 1.0])
    # A two-sided row: 1 <= z0 <= 2 with the minimiser at z0 = 0.
    r = s.solve(_problem(np.eye(2), [0.0, 0.0], [[1.0, 0.0]], [2.0], lo=[1.0]))
    assert np.allclose(r.solution, [1.0, 0.0]) and r.active == (0,)
    # Redundant, repeated and zero rows change nothing.
    G = np.vstack([box, box, [[0.0, 0.0]], [[1.0, 0.0]]])
    r = s.solve(_problem(np.eye(2), [-3.0, -0.5], G, [*ones, *ones, 0.0, 50.0]))
    assert np.allclose(r.solution, [1.0, 0.5])


def test_infeasible_and_bad_problems_never_raise() -> None:
    s = PlanarSolver()
    # z0 <= -1 and z0 >= 1.
    r = s.solve(_problem(np.eye(2), [0.0, 0.0], [[1.0, 0.0], [-1.0, 0.0]], [-1.0, -1.0]))
    assert r.status is SolveStatus.INFEASIBLE and r.solution is None
    # A triangle and a half-plane beyond it.
    tri = [[-1.0, 0.0], [0.0, -1.0], [1.0, 1.0], [1.0, 1.0]]
    r = s.solve(_problem(np.eye(2), [-5.0, -5.0], tri, [0.0, 0.0, 1.0, -0.5]))
    assert r.status is SolveStatus.INFEASIBLE
    # 0 <= -1.
    r = s.solve(_problem(np.eye(2), [0.0, 0.0], [[0.0, 0.0]], [-1.0]))
    assert r.status is SolveStatus.INFEASIBLE
    for P, f, G, h in (
        (np.eye(2), [math.nan, 0.0], [[1.0, 0.0]], [1.0]),
        (np.eye(2), [0.0, 0.0], [[math.inf, 0.0]], [1.0]),
        (np.eye(2), [0.0, 0.0], [[1.0, 0.0]], [math.nan]),
        (np.diag([1.0, -1.0]), [0.0, 0.0], [[1.0, 0.0]], [1.0]),  # not convex
        (np.eye(3), [0.0, 0.0, 0.0], [[1.0, 0.0, 0.0]], [1.0]),  # three unknowns
    ):
        r = s.solve(_problem(P, f, G, h))
        assert r.status is SolveStatus.FAILED and r.solution is None, r.message


def test_rows_that_hold_everywhere_in_b_are_dropped_without_changing_the_optimum() -> None:
    rng = np.random.default_rng(3)
    G_b, h_b = performance_region(np.zeros(2), 0.3, 22.0, 46.0, 0.123, 4)
    P = np.diag([12.0, 12.0])
    for _ in range(200):
        k = int(rng.integers(1, 12))
        ang = rng.uniform(-math.pi, math.pi, k)
        Gx = np.column_stack((np.cos(ang), np.sin(ang)))
        hx = rng.uniform(-10.0, 120.0, k)  # some bind, some hold on all of B (h >= 46)
        G, h = np.vstack((G_b, Gx)), np.concatenate((h_b, hx))
        Gn, hn = _needed(G, h, 46.0)
        assert Gn.shape[0] == G_b.shape[0] + int(np.sum(hx < 46.0))
        f = rng.normal(size=2) * 500.0
        a = PlanarSolver().solve(_problem(P, f, G, h))
        b = PlanarSolver().solve(_problem(P, f, Gn, hn))
        assert a.status is b.status
        if a.status is SolveStatus.OPTIMAL:
            assert np.allclose(a.solution, b.solution, atol=1e-9)


def test_waypoint_layer_flies_the_same_with_exact2d_as_with_daqp() -> None:
    """The bench case (paper formation past the paper's obstacles), 5 aircraft, 30 steps: the
    same waypoints, statuses and commands with either waypoint solver."""
    starts = [np.array([-250.0 * (k // 2), 30.0, 250.0 * (k % 2) - 250.0, 0.0]) for k in range(5)]
    obstacles = [Obstacle(0, (2600.0, 250.0), 500.0), Obstacle(1, (5200.0, -350.0), 500.0)]
    runs = []
    for wp in ("daqp", "exact2d"):
        planners = [DmpcPlanner(k, {"DMPC_WP_SOLVER": SOLVERS.index(wp)}, s)
                    for k, s in enumerate(starts)]
        assert planners[0].wcfg.solver == wp
        A, B = planners[0].mpc.model.A, planners[0].mpc.model.B
        xs = [s.copy() for s in starts]
        plans: dict = {}
        out = []
        for t in range(30):
            new = {}
            for k, p in enumerate(planners):
                st = p.step(float(t), xs[k], goal_ne_m=(8000.0, 0.0) if k == 0 else None,
                            neighbours=[pl for j, pl in plans.items() if j != k],
                            obstacles=obstacles, formation=paper_formation())
                new[k] = st.plan
                xs[k] = A @ xs[k] + B @ np.asarray(st.accel_ne_m_s2)
                out.append((st.waypoint.status, st.waypoint.point, st.accel_ne_m_s2))
            plans = new
        runs.append(out)
    for (s0, p0, a0), (s1, p1, a1) in zip(*runs, strict=True):
        assert s0 is s1
        assert np.max(np.abs(p0 - p1)) < 1e-5
        assert np.max(np.abs(np.subtract(a0, a1))) < 1e-5


@pytest.mark.parametrize("slices", [1, 5])
def test_a_far_obstacle_changes_no_waypoint(slices: int) -> None:
    """An obstacle whose rows (1b) and look-ahead rows cannot bind anywhere in B is dropped
    from the QPs, and the look-ahead slices merge into one QP over their union: the waypoints
    are those of the same flight without the obstacle, whatever the slice count."""
    cfg = WaypointConfig(tau_s=1.0, delta_m=10.0, turn_slices=slices)
    far = [Obstacle(0, (1500.0, 2500.0), 300.0)]  # 2.9 km away; the track stays 2.3 km clear
    gens = [WaypointGenerator(cfg, 1, np.zeros(2), 0.3) for _ in range(2)]
    goal = np.array([3000.0, -500.0])
    for k in range(40):
        a = gens[0].step(float(k + 1), goal_ne_m=goal, obstacles=far)
        b = gens[1].step(float(k + 1), goal_ne_m=goal)
        assert a.status is b.status is WaypointStatus.OPTIMAL
        assert np.allclose(a.point, b.point, rtol=0.0, atol=1e-9), k
        assert a.n_constraints == b.n_constraints + 1  # the row (1b) is still counted


def test_resumed_from_a_prefix_gives_the_optimum_of_all_the_rows() -> None:
    # The slices of a stage share their first rows: add_rows resumes Seidel's method from
    # the prefix's optimum instead of solving afresh; the result must be the same.
    rng = np.random.default_rng(11)
    solver = PlanarSolver()
    seen = {SolveStatus.OPTIMAL: 0, SolveStatus.INFEASIBLE: 0}
    for _ in range(600):
        prob = _random_problem(rng, feasible=bool(rng.random() < 0.7))
        H = (float(prob.H[0, 0]), float(prob.H[0, 1]), float(prob.H[1, 1]))
        f = (float(prob.f[0]), float(prob.f[1]))
        rows = [(float(a), float(b), float(hh), k)
                for k, ((a, b), hh) in enumerate(zip(prob.A, prob.hi, strict=True))]
        cut = int(rng.integers(0, len(rows) + 1))
        whole = solver.solve_rows(H, f, rows)
        resumed = solver.result(solver.add_rows(solver.add_rows(solver.begin(H, f), rows[:cut]),
                                                rows[cut:]), 0.0)
        assert resumed.status is whole.status
        seen[whole.status] = seen.get(whole.status, 0) + 1
        if whole.status is SolveStatus.OPTIMAL:
            assert np.array_equal(resumed.solution, whole.solution)
            assert resumed.active == whole.active
    assert seen[SolveStatus.OPTIMAL] > 100 and seen[SolveStatus.INFEASIBLE] > 50, seen


def test_a_non_finite_row_fails_rather_than_being_taken_as_met() -> None:
    solver = PlanarSolver()
    for bad in ((math.nan, 1.0, 5.0), (1.0, 0.0, math.inf), (math.inf, 0.0, 1.0),
                (0.0, 1.0, -math.inf)):
        res = solver.solve_rows((2.0, 0.0, 2.0), (-4.0, 0.0), [(1.0, 0.0, 10.0, 0),
                                                               (*bad, 1)])
        assert res.status is SolveStatus.FAILED, bad
        assert "non-finite" in res.message


def _soft_as_qp(H, f, hard, soft, weight) -> QPProblem:
    """The soft look-ahead QP (PlanarSolver.solve_soft) as a general QP in (z0, z1, s)."""
    A = [[0.0, 0.0, -1.0]] + [[g0, g1, 0.0] for g0, g1, _ in hard] + [
        [g0, g1, -1.0] for g0, g1, _ in soft]
    h = [0.0] + [hv for *_, hv in hard] + [hv for *_, hv in soft]
    p00, p01, p11 = H
    P = [[p00, p01, 0.0], [p01, p11, 0.0], [0.0, 0.0, weight]]
    return _problem(P, [*f, 0.0], A, h)


def test_soft_qp_matches_its_closed_form_with_one_soft_row() -> None:
    """``H = p I``, one soft row broken by the unconstrained optimum ``u``: the slack is
    ``(g . u - h) / (1 + weight |g|^2 / p)`` and ``z = u - weight s g / p`` (the KKT point)."""
    p, f, g, hv, weight = 3.0, (-30.0, 12.0), (0.6, 0.8), 1.0, 50.0
    u = np.array(f) / -p
    s = (np.dot(g, u) - hv) / (1.0 + weight * np.dot(g, g) / p)
    assert s > 0.0
    got = PlanarSolver().solve_soft((p, 0.0, p), f, [], [(*g, hv)], weight)
    assert got is not None
    np.testing.assert_allclose(got, [*(u - weight * s * np.array(g) / p), s], rtol=1e-12)
    # Met by u already: no slack, u itself.
    got = PlanarSolver().solve_soft((p, 0.0, p), f, [], [(*g, 100.0)], weight)
    assert got == (u[0], u[1], 0.0)


def test_soft_qp_same_optimum_as_daqp_on_random_problems() -> None:
    """Random strictly convex costs, hard rows around a point that meets them (or not), soft
    rows anywhere and weights from 1 to 1e8 (the waypoint layer's is ~1e7): the same verdict
    and optimum as DAQP on the same problem in three unknowns."""
    rng = np.random.default_rng(11)
    ours = PlanarSolver()
    optimal = infeasible = slack = 0
    for k in range(1500):
        L = rng.normal(size=(2, 2))
        P = L @ L.T + rng.uniform(0.01, 2.0) * np.eye(2)
        H = (float(P[0, 0]), float(P[0, 1]), float(P[1, 1]))
        f = tuple(float(v) for v in rng.normal(size=2) * rng.choice([1.0, 30.0, 300.0]))
        x0 = rng.normal(size=2) * 20.0
        m_h, m_s = int(rng.integers(0, 30)), int(rng.integers(1, 8))
        Gh = rng.normal(size=(m_h, 2)) * rng.uniform(0.1, 10.0, size=(m_h, 1))
        hh = Gh @ x0 + (rng.exponential(5.0, size=m_h) if k % 3 else rng.normal(size=m_h) * 10)
        Gs = rng.normal(size=(m_s, 2))
        hs = rng.normal(size=m_s) * 30.0
        hard = [(float(a), float(b), float(c)) for (a, b), c in zip(Gh, hh, strict=True)]
        soft = [(float(a), float(b), float(c)) for (a, b), c in zip(Gs, hs, strict=True)]
        weight = float(10.0 ** rng.uniform(0.0, 8.0))
        prob = _soft_as_qp(H, f, hard, soft, weight)
        got = ours.solve_soft(H, f, hard, soft, weight)
        ref = make_solver("daqp").solve(prob)
        assert (got is not None) == (ref.status is SolveStatus.OPTIMAL), (k, ref.message)
        if k % 3:  # x0 meets every hard row: never infeasible
            assert got is not None, k
        if got is None:
            infeasible += 1
            continue
        optimal += 1
        slack += got[2] > 1e-9
        assert ref.solution is not None and ref.objective is not None
        scale = 1.0 + float(np.max(np.abs(ref.solution)))
        assert np.max(np.abs(np.array(got) - ref.solution)) <= 1e-6 * scale, (k, weight)
        assert prob.violation(np.array(got)) <= 1e-8 * scale
        obj = 0.5 * np.array(got) @ prob.H @ np.array(got) + prob.f @ np.array(got)
        assert obj <= ref.objective + 1e-7 * (1.0 + abs(ref.objective))
    assert optimal > 900 and infeasible > 100 and slack > 300


def test_soft_qp_refuses_bad_data_without_raising() -> None:
    sv = PlanarSolver()
    assert sv.solve_soft((1.0, 0.0, 1.0), (0.0, 0.0), [(1.0, 0.0, -1.0), (-1.0, 0.0, -1.0)],
                         [(0.0, 1.0, 0.0)], 10.0) is None  # z0 <= -1 and z0 >= 1
    assert sv.solve_soft((1.0, 0.0, 1.0), (math.nan, 0.0), [], [(1.0, 0.0, 0.0)], 10.0) is None
    assert sv.solve_soft((1.0, 0.0, 1.0), (0.0, 0.0), [(math.inf, 0.0, -1.0)], [], 10.0) is None
    assert sv.solve_soft((1.0, 2.0, 1.0), (0.0, 0.0), [], [(1.0, 0.0, 0.0)], 10.0) is None
    assert sv.solve_soft((1.0, 0.0, 1.0), (0.0, 0.0), [], [(1.0, 0.0, -1.0)], 0.0) is None
    assert sv.solve_soft((1.0, 0.0, 1.0), (0.0, 0.0), [(0.0, 0.0, -1.0)], [], 10.0) is None
