"""Reference layer (13)-(14), robust tube MPC (15)-(19) and its solver layer."""

import dataclasses

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.dmpc import (
    PARAMS,
    SOLVER_NAMES,
    DMPCConfig,
    KeepOut,
    QPProblem,
    ReferenceConfig,
    SolveStatus,
    StateReference,
    TubeConfig,
    TubeMPC,
    condensed_hessians,
    make_solver,
    reference_window,
)
from autopilot.dmpc.model import double_integrator
from autopilot.dmpc.state_reference import ReferenceState, reference_gain
from autopilot.params import ParamTable

SOLVERS = ["daqp", "proxsuite", "qpsolvers:daqp", "qpsolvers:proxqp"]
N = 20


def line(t0: int, n: int, v=(30.0, 10.0), p0=(0.0, 0.0)) -> np.ndarray:
    """Points of a straight line at constant speed, z~(t0..t0+n)."""
    k = np.arange(t0, t0 + n + 1)[:, None]
    return np.asarray(p0) + k * np.asarray(v)


def windows(cfg: DMPCConfig, x0, z) -> tuple[np.ndarray, np.ndarray]:
    m = double_integrator(cfg.tau)
    w = reference_window(m, reference_gain(m, cfg.reference), ReferenceState.at(x0), z,
                         cfg.reference.feedforward)
    return w.x, w.u


# Everything wide open, so that no constraint is active.
LOOSE = DMPCConfig(a_max=30.0, v_max=200.0, dz=1e4, kappa=100.0)
# Tube gain = the LQR of the MPC's own (Q, R): P of (18) is then the Riccati solution.
LQR_TUBE = dataclasses.replace(
    LOOSE, tube=TubeConfig(qk_pos=LOOSE.q_pos, qk_vel=LOOSE.q_vel, rk=LOOSE.r))


def dare_gain(cfg: DMPCConfig):
    m = double_integrator(cfg.tau)
    Q, R = cfg.weights()
    P = scipy.linalg.solve_discrete_are(m.A, m.B, Q, R)
    return -np.linalg.solve(R + m.B.T @ P @ m.B, m.B.T @ P @ m.A), P


# -- reference layer --------------------------------------------------------------------------

def test_reference_layer_tracks_a_straight_line_with_zero_steady_state_error():
    m = double_integrator(1.0)
    sr = StateReference(m, ReferenceConfig(), [50.0, 0.0, -40.0, 0.0])  # off the line, at rest
    for t in range(120):
        w = sr.step(line(t, N))
    z = line(119, N)
    assert np.allclose(w.x[:, [0, 2]], z, atol=1e-6)
    assert np.allclose(w.x[:, [1, 3]], [30.0, 10.0], atol=1e-6)
    assert np.allclose(w.u, 0.0, atol=1e-6)
    assert np.allclose(sr.state.e, 0.0, atol=1e-6)


def test_reference_layer_is_consistent_with_the_nominal_model_and_shifts():
    m = double_integrator(1.0)
    g = reference_gain(m, ReferenceConfig())
    assert np.max(np.abs(np.linalg.eigvals(g.A_aug + g.B_aug @ np.hstack([g.Kx, g.Ke])))) < 1
    z = line(0, N, v=(25.0, 0.0)) + np.column_stack([np.zeros(N + 1), 3.0 * np.arange(N + 1)])
    w = reference_window(m, g, ReferenceState.at([0.0, 20.0, 5.0, 0.0]), z)
    assert np.allclose(w.x[1:], w.x[:-1] @ m.A.T + w.u @ m.B.T)
    # The next window starts from next_state and reproduces the same trajectory.
    w2 = reference_window(m, g, w.next_state, np.vstack([z[1:], 2 * z[-1] - z[-2]]))
    assert np.allclose(w2.x[: N - 1], w.x[1:N]) and np.allclose(w2.u[: N - 2], w.u[1: N - 1])


@pytest.mark.parametrize("ff", [True, False])
def test_reference_layer_matrix_equals_the_loop_and_keeps_its_nan_semantics(ff):
    m = double_integrator(1.0)
    rng = np.random.default_rng(3)
    sr = StateReference(m, ReferenceConfig(feedforward=ff), [50.0, 20.0, -40.0, 5.0])
    for _ in range(5):
        st = sr.state
        z = line(0, N, v=(30.0, -8.0), p0=(4000.0, -2500.0)) + rng.normal(0, 20, (N + 1, 2))
        w = sr.step(z)
        ref = reference_window(m, sr.gain, st, z, ff)
        for a, b in ((w.x, ref.x), (w.u, ref.u), (sr.state.x, ref.next_state.x),
                     (sr.state.e, ref.next_state.e)):
            assert np.allclose(a, b, rtol=1e-10, atol=1e-8)
    # A NaN point reaches only the outputs downstream of it, as in the loop.
    z = line(0, N)
    z[N] = np.nan
    w = StateReference(m, ReferenceConfig(feedforward=ff), [0.0, 30.0, 0.0, 10.0]).step(z)
    assert np.isfinite(w.x[0]).all() and np.isfinite(w.u[0]).all()


def test_paper_law_without_feedforward_lags_a_ramp():
    m = double_integrator(1.0)
    sr = StateReference(m, ReferenceConfig(feedforward=False), [0.0, 30.0, 0.0, 10.0])
    for t in range(150):
        w = sr.step(line(t, N))
    # Constant speed reached but a constant along-track lag: documented in docs/dmpc.md.
    assert np.allclose(w.x[0, [1, 3]], [30.0, 10.0], atol=1e-6)
    assert np.linalg.norm(w.x[0, [0, 2]] - line(149, 0)[0]) > 10.0


# -- MPC: unconstrained = LQ ------------------------------------------------------------------

def test_p_is_riccati_when_the_tube_gain_is_the_lqr_of_q_r():
    mpc = TubeMPC(LQR_TUBE)
    K, P = dare_gain(LQR_TUBE)
    assert np.allclose(mpc.K, K, atol=1e-10) and np.allclose(mpc.tube.P, P, rtol=1e-9)


@pytest.mark.parametrize("free", [False, True])
def test_unconstrained_tube_mpc_is_the_infinite_horizon_lq_law(free):
    cfg = dataclasses.replace(LQR_TUBE, free_initial_state=free)
    mpc = TubeMPC(cfg)
    K, _ = dare_gain(cfg)
    xr, ur = windows(cfg, [0.0, 30.0, 0.0, 10.0], line(0, N))
    x = xr[0] + np.array([3.0, -1.0, -2.0, 0.5])
    res = mpc.step(x, xr, ur)
    assert res.status is SolveStatus.OPTIMAL and res.active == ()
    # Finite horizon with the Riccati terminal cost = infinite-horizon LQ: u = u~ + K (x - x~).
    # With x^(t) free, the applied input (19) is the same: u^ = u~ + K(x^ - x~) then
    # u = u^ + K(x - x^) = u~ + K(x - x~) whatever x^ the optimiser picks.
    assert np.allclose(res.applied_u, ur[0] + K @ (x - xr[0]), atol=1e-7)
    assert np.allclose(res.u_hat, ur + (res.x_hat[:-1] - xr[:-1]) @ K.T, atol=1e-7)
    if free:
        assert np.allclose(res.x_hat0, xr[0], atol=1e-7)  # x - x~ in eps: no cost to x^ = x~
    else:
        assert np.allclose(res.x_hat0, x)


def test_unconstrained_nominal_mpc_is_the_finite_horizon_riccati_recursion():
    # Tube gain different from the LQR of (Q, R): the optimum is the time-varying LQ law of
    # the backward Riccati recursion from P_N = P (18), independent of the parameterisation.
    cfg = dataclasses.replace(LOOSE, free_initial_state=False,
                              tube=TubeConfig(qk_pos=0.3, qk_vel=5.0, rk=0.7))
    mpc = TubeMPC(cfg)
    A, B, Q, R = mpc.model.A, mpc.model.B, mpc.Q, mpc.R
    Pj = mpc.tube.P
    gains = []
    for _ in range(N):
        Kj = -np.linalg.solve(R + B.T @ Pj @ B, B.T @ Pj @ A)
        Pj = Q + A.T @ Pj @ (A + B @ Kj)
        gains.append(Kj)
    K0 = gains[-1]
    xr, ur = windows(cfg, [0.0, 30.0, 0.0, 10.0], line(0, N))
    x = xr[0] + np.array([-4.0, 2.0, 1.0, -1.0])
    res = mpc.step(x, xr, ur)
    assert res.status is SolveStatus.OPTIMAL
    assert np.allclose(res.u_hat[0], ur[0] + K0 @ (x - xr[0]), atol=1e-7)
    assert np.allclose(res.applied_u, res.u_hat[0], atol=1e-12)  # x^ = x: no tube term


# -- MPC: constraints and solvers -------------------------------------------------------------

def constrained_case(cfg: DMPCConfig):
    """Aircraft 10 m behind and 8 m east of its reference, 5 m/s slow: inputs and (15c) active."""
    xr, ur = windows(cfg, [0.0, 30.0, 0.0, 0.0], line(0, N, v=(30.0, 0.0)))
    x = xr[0] + np.array([-10.0, -5.0, 8.0, 3.0])
    return x, xr, ur


@pytest.mark.parametrize("free", [True, False])
def test_condensed_qp_data_from_one_matrix_equal_their_definitions(free):
    cfg = dataclasses.replace(DMPCConfig(), free_initial_state=free)
    mpc = TubeMPC(cfg)
    x, xr, ur = constrained_case(cfg)
    xr = xr + np.array([3000.0, 0.0, -1200.0, 0.0])  # far from the origin, as in flight
    x = x + np.array([3000.0, 0.0, -1200.0, 0.0])
    prob, yoff = mpc._problem(x, xr, ur)
    yoff_d, f_d, const_d = mpc._terms(x, xr, ur)
    assert np.allclose(yoff, yoff_d, rtol=1e-9, atol=1e-7)
    assert np.allclose(prob.f, f_d, rtol=1e-9, atol=1e-6)
    assert np.allclose(prob.hi, mpc._hi0 - const_d, rtol=1e-9, atol=1e-6)
    assert np.allclose(prob.lo, mpc._lo0 - const_d, rtol=1e-9, atol=1e-6)


@pytest.mark.parametrize("free", [True, False])
def test_qp_data_from_the_reference_layers_input_equal_those_from_its_window(free):
    """bind_reference: F [x; s] gives the QP data of M [x; vec x~; vec u~], and the step the
    same plan, for a window far from the origin with a curve in it."""
    cfg = dataclasses.replace(DMPCConfig(), free_initial_state=free)
    mpc = TubeMPC(cfg)
    sr = StateReference(mpc.model, cfg.reference, [3000.0, 28.0, -1200.0, 4.0], n=N)
    mpc.bind_reference(sr.window_map(N))
    k = np.arange(N + 1, dtype=float)
    z = np.column_stack([3000.0 + 30.0 * k, -1200.0 + 0.2 * k ** 2])
    w = sr.step(z)
    assert w.source is not None
    x = w.x[0] + np.array([-10.0, -5.0, 8.0, 3.0])
    prob_m, yoff_m = mpc._problem(x, w.x, w.u)
    prob_f, yoff_f = mpc._problem(x, w.x, w.u, w.source)
    assert np.allclose(yoff_f, yoff_m, rtol=1e-9, atol=1e-7)
    assert np.allclose(prob_f.f, prob_m.f, rtol=1e-9, atol=1e-6)
    assert np.allclose(prob_f.hi, prob_m.hi, rtol=1e-9, atol=1e-6)
    assert np.allclose(prob_f.lo, prob_m.lo, rtol=1e-9, atol=1e-6)
    a = mpc.step(x, w.x, w.u, w.source)
    mpc.reset()
    b = mpc.step(x, w.x, w.u)
    assert a.status is b.status is SolveStatus.OPTIMAL
    assert np.allclose(a.applied_u, b.applied_u, rtol=1e-9, atol=1e-9)
    assert np.allclose(a.x_hat, b.x_hat, rtol=1e-9, atol=1e-6)
    with pytest.raises(ValueError, match="window map"):
        mpc.bind_reference(np.zeros((3, 48)))


@pytest.mark.parametrize("free", [True, False])
def test_explicit_region_gives_the_qps_plan_exactly_where_no_row_is_active(free):
    """A step given the reference layer's input takes the unconstrained law (one product, no
    solve) exactly when the QP's optimum has no active row, and gives the QP's plan, input and
    cost there; elsewhere the QP, as before. States from on the reference to far off it, and a
    keep-out circle on the way in some steps (the explicit plan then goes to the QP too)."""
    cfg = dataclasses.replace(DMPCConfig(), free_initial_state=free)
    a, b = TubeMPC(cfg), TubeMPC(cfg)
    sr = StateReference(a.model, cfg.reference, [3000.0, 30.0, -1200.0, 0.0], n=N)
    a.bind_reference(sr.window_map(N))
    rng = np.random.default_rng(7)
    explicit_expected = 0
    for t in range(300):
        k = np.arange(t, t + N + 1, dtype=float)
        # A straight leg, then a gentle curve (0.1 m/s^2 across the track) from t = 150.
        z = np.column_stack([3000.0 + 30.0 * k,
                             -1200.0 + 0.05 * np.maximum(k - 150.0, 0.0) ** 2])
        w = sr.step(z)
        x = w.x[0] + rng.normal(scale=[3.0, 1.5, 3.0, 1.5]) * rng.choice([0.0, 0.1, 1.0, 4.0])
        keep = [KeepOut((float(w.x[8, 0]), float(w.x[8, 2]) + 20.0), (0.0, 0.0), 30.0)] \
            if t % 10 == 0 else []
        before = a.explicit_steps
        ra = a.step(x, w.x, w.u, w.source, keep_out=keep)
        a.reset()  # both cold: the QP's warm start must not tell them apart
        rb = b.step(x, w.x, w.u, keep_out=keep)
        b.reset()
        assert ra.status is rb.status and ra.keep_out_rows == rb.keep_out_rows
        if not keep:
            unconstrained = rb.status is SolveStatus.OPTIMAL and rb.active == ()
            explicit_expected += unconstrained
            assert (a.explicit_steps > before) == unconstrained, (t, rb.status, rb.active)
        assert np.allclose(ra.applied_u, rb.applied_u, rtol=1e-9, atol=1e-9)
        assert np.allclose(ra.x_hat, rb.x_hat, rtol=1e-12, atol=1e-7)
        assert np.allclose(ra.u_hat, rb.u_hat, rtol=1e-9, atol=1e-9)
        assert (ra.cost is None and rb.cost is None) or ra.cost == pytest.approx(
            rb.cost, rel=1e-7, abs=1e-7)
    # Both ways taken often: the region is neither empty nor everything.
    assert 50 <= explicit_expected <= 250, explicit_expected
    nan = a.step(np.full(4, np.nan), w.x, w.u, w.source)
    assert nan.fallback and a.explicit_steps >= explicit_expected


def test_reported_cost_is_the_cost_15_of_the_plan():
    cfg = DMPCConfig(dz=20.0)
    mpc = TubeMPC(cfg)
    x, xr, ur = constrained_case(cfg)
    res = mpc.step(x, xr, ur)
    assert res.status is SolveStatus.OPTIMAL
    Y = np.concatenate([(res.x_hat - xr).reshape(-1), (res.u_hat - ur).reshape(-1)])
    assert res.cost == pytest.approx(float(Y @ mpc._W @ Y), rel=1e-9)


def test_solvers_agree_on_a_constrained_case():
    cfg = DMPCConfig(dz=20.0)
    sols = {}
    for name in SOLVERS:
        mpc = TubeMPC(cfg, solver=name)
        res = mpc.step(*constrained_case(cfg))
        assert res.status is SolveStatus.OPTIMAL, name
        assert any(a.startswith("input") for a in res.active), (name, res.active)
        assert any(a.startswith("tube0") for a in res.active), (name, res.active)
        sols[name] = res
    ref = sols["daqp"]
    for name, res in sols.items():
        assert np.allclose(res.u_hat, ref.u_hat, atol=1e-6), name
        assert np.allclose(res.x_hat, ref.x_hat, atol=1e-6), name
        assert np.allclose(res.applied_u, ref.applied_u, atol=1e-6), name
    assert np.all(np.abs(ref.u_hat) <= TubeMPC(cfg).a_max_tight + 1e-7)


def test_daqp_without_a_workspace_solves_as_the_persistent_one():
    cfg = DMPCConfig(dz=20.0)
    prob = TubeMPC(cfg).qp_problem(*constrained_case(cfg))
    assert not prob.H.flags.writeable  # the MPC's own arrays, which DAQP may not write
    a = make_solver("daqp").solve(prob)
    b = make_solver("daqp", persistent=False).solve(prob)
    assert a.status is b.status is SolveStatus.OPTIMAL
    assert np.allclose(a.solution, b.solution, atol=1e-9) and a.active == b.active
    bad = dataclasses.replace(prob, f=np.full_like(prob.f, np.nan))
    assert make_solver("daqp", persistent=False).solve(bad).status is SolveStatus.FAILED


@pytest.mark.parametrize("name", ["daqp", "proxsuite"])
def test_persistent_solvers_warm_start_to_the_same_answers_as_cold(name):
    cfg = DMPCConfig(dz=20.0)
    warm = TubeMPC(cfg, solver=name)
    x, xr, ur = constrained_case(cfg)
    rng = np.random.default_rng(5)
    for _ in range(5):
        xi = x + rng.normal(scale=[0.5, 0.2, 0.5, 0.2])
        a = warm.step(xi, xr, ur)
        b = TubeMPC(cfg, solver=name).step(xi, xr, ur)
        assert a.status is b.status is SolveStatus.OPTIMAL
        assert np.allclose(a.u_hat, b.u_hat, atol=1e-6)


def test_proxsuite_warm_start_is_still_broken_so_it_stays_off():
    # If this starts failing, proxsuite fixed warm starts after update(): consider turning
    # ProxsuiteSolver.warm_start on (and delete this test).
    from autopilot.dmpc import ProxsuiteSolver

    assert ProxsuiteSolver().warm_start is False
    cfg = DMPCConfig(dz=20.0)
    mpc = TubeMPC(cfg)
    x, xr, ur = constrained_case(cfg)
    rng = np.random.default_rng(5)
    warm = ProxsuiteSolver(warm_start=True)
    n_stale = 0
    for _ in range(5):
        p = mpc.qp_problem(x + rng.normal(scale=[0.5, 0.2, 0.5, 0.2]), xr, ur)
        a, b = warm.solve(p), ProxsuiteSolver().solve(p)
        assert a.solution is not None and b.solution is not None
        n_stale += not np.allclose(a.solution, b.solution, atol=1e-3)
    assert n_stale > 0


def test_closed_loop_with_disturbances_in_w_stays_in_the_tube():
    cfg = DMPCConfig()
    mpc = TubeMPC(cfg)
    sr = StateReference(mpc.model, cfg.reference, [0.0, 30.0, 0.0, 0.0])
    D, lo, hi = mpc.tube.eps.outer_polytope()
    rng = np.random.default_rng(6)
    x = np.array([2.0, 29.0, -1.0, 0.5])
    wb = cfg.tube.w_bound()
    for t in range(60):
        # A gentle right turn after t = 20 (within the tightened speed bound over the window).
        k = np.arange(t, t + N + 1)
        z = np.column_stack([30.0 * k, 0.1 * np.maximum(k - 20, 0) ** 2])
        w = sr.step(z)
        res = mpc.step(x, w.x, w.u)
        assert res.status is SolveStatus.OPTIMAL, t
        e = x - res.x_hat0
        assert np.all(D @ e <= hi + 1e-6) and np.all(D @ e >= lo - 1e-6)
        assert np.all(np.abs(res.applied_u) <= cfg.a_max + 1e-9)
        x = mpc.model.A @ x + mpc.model.B @ res.applied_u + rng.choice([-1.0, 1.0], 4) * wb
    assert mpc.fallback_count == 0


# -- fallbacks --------------------------------------------------------------------------------

def infeasible_case(cfg: DMPCConfig):
    """1 km from the reference with Delta_z = 1 m: (15c) and (15d) cannot both hold."""
    xr, ur = windows(cfg, [0.0, 30.0, 0.0, 0.0], line(0, cfg.n, v=(30.0, 0.0)))
    return xr[0] + np.array([1000.0, 0.0, 0.0, 0.0]), xr, ur


@pytest.mark.parametrize("name", SOLVERS)
def test_infeasible_problem_falls_back_without_raising(name):
    cfg = DMPCConfig(dz=1.0)
    mpc = TubeMPC(cfg, solver=name)
    x, xr, ur = infeasible_case(cfg)
    res = mpc.step(x, xr, ur)
    assert res.fallback and res.status is SolveStatus.FALLBACK_REFERENCE
    assert res.qp_status in (SolveStatus.INFEASIBLE, SolveStatus.FAILED)
    assert np.all(np.isfinite(res.applied_u)) and np.all(np.isfinite(res.x_hat))
    assert np.max(np.abs(res.applied_u)) <= cfg.a_max + 1e-12
    # With a plan in hand the fallback is the shifted plan; the solver recovers afterwards.
    ok = mpc.step(xr[0], xr, ur)
    assert ok.status is SolveStatus.OPTIMAL
    sh = mpc.step(x, xr, ur)
    assert sh.status is SolveStatus.FALLBACK_SHIFTED
    assert np.allclose(sh.u_hat[:-1], ok.u_hat[1:]) and np.allclose(sh.u_hat[-1], ok.u_hat[-1])
    assert np.allclose(sh.x_hat0, ok.x_hat[1])
    assert mpc.fallback_count == 2
    assert mpc.step(xr[0], xr, ur).status is SolveStatus.OPTIMAL


# -- keep-out circles (ours: x~ cuts corners between layer 1's points) --------------------------


def keep_out_case(cfg: DMPCConfig):
    """A straight reference north at 35 m/s whose steps 8..12 pass 25 m inside a 60 m circle."""
    xr, ur = windows(cfg, [0.0, 35.0, 0.0, 0.0], line(0, cfg.n, v=(35.0, 0.0)))
    return xr[0].copy(), xr, ur, KeepOut((350.0, -35.0), (0.0, 0.0), 60.0)


def plan_clearance(res, k: KeepOut, tau: float) -> float:
    c = k.centres(len(res.x_hat) - 1, tau)[1:]
    return float((np.hypot(*(res.x_hat[1:, ::2] - c).T) - k.radius_m).min())


@pytest.mark.parametrize("name", ["daqp", "proxsuite"])
def test_keep_out_pushes_the_plan_out_of_a_circle_the_reference_cuts(name):
    cfg = DMPCConfig()
    x, xr, ur, k = keep_out_case(cfg)
    plain = TubeMPC(cfg, solver=name).step(x, xr, ur)
    assert plain.status is SolveStatus.OPTIMAL and plain.keep_out_rows == 0
    assert plan_clearance(plain, k, cfg.tau) < -20.0  # it tracks x~, 25 m inside
    mpc = TubeMPC(cfg, solver=name)
    res = mpc.step(x, xr, ur, keep_out=[k])
    assert res.status is SolveStatus.OPTIMAL and not res.fallback
    assert res.keep_out_rows > 0 and mpc.keep_out_solves == 1 and mpc.keep_out_failures == 0
    assert plan_clearance(res, k, cfg.tau) >= -1e-4
    assert any(a.startswith("keep_out[h=0,") for a in res.active), res.active
    # The plan goes round on the side away from the centre (east), as x~ lies on that side.
    assert float(res.x_hat[10, 2]) > float(plain.x_hat[10, 2]) + 20.0
    # The plan is the nominal model's and its inputs stay in the tightened U.
    m = double_integrator(cfg.tau)
    assert np.allclose(res.x_hat[1:], res.x_hat[:-1] @ m.A.T + res.u_hat @ m.B.T, atol=1e-6)
    assert np.all(np.abs(res.u_hat) <= mpc.a_max_tight + 1e-6)


def test_keep_out_leaves_a_clear_plan_alone():
    cfg = DMPCConfig()
    x, xr, ur, k = keep_out_case(cfg)
    far = KeepOut((350.0, -200.0), (0.0, 0.0), 60.0)
    mpc = TubeMPC(cfg)
    res = mpc.step(x, xr, ur, keep_out=[far])
    plain = TubeMPC(cfg).step(x, xr, ur)
    assert res.keep_out_rows == 0 and mpc.keep_out_solves == 0
    assert np.array_equal(res.x_hat, plain.x_hat) and np.array_equal(res.applied_u,
                                                                       plain.applied_u)


def test_a_moving_circle_is_kept_out_of_where_it_will_be():
    cfg = DMPCConfig()
    x, xr, ur, _ = keep_out_case(cfg)
    # Head-on at 30 m/s: where it is now, beyond the plan's end (x~_20 is 300 m from it);
    # where it will be, 17 m over the path at step 15.
    k = KeepOut((1000.0, -35.0), (-30.0, 0.0), 60.0)
    still = KeepOut(k.centre_ne_m, (0.0, 0.0), k.radius_m)
    plain = TubeMPC(cfg).step(x, xr, ur)
    assert plan_clearance(plain, still, cfg.tau) > 200.0
    assert plan_clearance(plain, k, cfg.tau) < -15.0
    res = TubeMPC(cfg).step(x, xr, ur, keep_out=[k])
    assert res.keep_out_rows > 0 and plan_clearance(res, k, cfg.tau) >= -1e-4


def test_an_unreachable_keep_out_keeps_the_plain_plan_and_counts_it():
    cfg = DMPCConfig()
    x, xr, ur, _ = keep_out_case(cfg)
    # The aircraft is 20 m inside a 420 m circle and flies at its centre: no plan gets out.
    k = KeepOut((400.0, 0.0), (0.0, 0.0), 420.0)
    mpc = TubeMPC(cfg)
    res = mpc.step(x, xr, ur, keep_out=[k])
    plain = TubeMPC(cfg).step(x, xr, ur)
    assert res.status is SolveStatus.OPTIMAL and not res.fallback
    assert res.keep_out_rows == -1 and mpc.keep_out_failures == 1
    assert np.array_equal(res.applied_u, plain.applied_u)


def test_a_non_finite_keep_out_circle_is_left_out():
    cfg = DMPCConfig()
    x, xr, ur, k = keep_out_case(cfg)
    bad = KeepOut((float("nan"), 0.0), (0.0, 0.0), 60.0)
    res = TubeMPC(cfg).step(x, xr, ur, keep_out=[bad])
    assert res.status is SolveStatus.OPTIMAL and res.keep_out_rows == 0
    both = TubeMPC(cfg).step(x, xr, ur, keep_out=[bad, k])
    assert both.keep_out_rows > 0 and plan_clearance(both, k, cfg.tau) >= -1e-4


def test_shifted_plan_expires_after_n_fallbacks():
    cfg = DMPCConfig(dz=1.0, n=5)
    mpc = TubeMPC(cfg)
    x, xr, ur = infeasible_case(cfg)
    assert mpc.step(xr[0], xr, ur).status is SolveStatus.OPTIMAL
    st = [mpc.step(x, xr, ur).status for _ in range(7)]
    assert st[:5] == [SolveStatus.FALLBACK_SHIFTED] * 5
    assert st[5:] == [SolveStatus.FALLBACK_REFERENCE] * 2
    assert mpc.consecutive_fallbacks == 7


@pytest.mark.parametrize("name", SOLVERS)
def test_nan_measurement_gives_a_finite_fallback(name):
    cfg = DMPCConfig()
    mpc = TubeMPC(cfg, solver=name)
    xr, ur = windows(cfg, [0.0, 30.0, 0.0, 0.0], line(0, N, v=(30.0, 0.0)))
    bad = np.array([np.nan, 30.0, 0.0, 0.0])
    r0 = mpc.step(bad, xr, ur)
    assert r0.fallback and np.all(np.isfinite(r0.applied_u)) and np.all(np.isfinite(r0.x_hat))
    assert mpc.step(xr[0], xr, ur).status is SolveStatus.OPTIMAL
    r1 = mpc.step(bad, xr, ur)
    assert r1.status is SolveStatus.FALLBACK_SHIFTED and np.all(np.isfinite(r1.applied_u))
    ur_bad = ur.copy()
    ur_bad[:] = np.inf
    mpc.reset()
    r2 = mpc.step(bad, xr, ur_bad)
    assert r2.status is SolveStatus.FALLBACK_HOLD and np.array_equal(r2.applied_u, [0.0, 0.0])


@pytest.mark.parametrize("name", SOLVERS)
def test_qp_layer_never_raises_on_bad_data(name):
    s = make_solver(name)
    p = QPProblem(H=np.eye(2), f=np.array([np.nan, 0.0]), A=np.eye(2), lo=-np.ones(2),
                  hi=np.ones(2))
    assert s.solve(p).status is SolveStatus.FAILED
    p = QPProblem(H=np.eye(2), f=np.zeros(2), A=np.array([[1.0, 0.0], [1.0, 0.0]]),
                  lo=np.array([1.0, -np.inf]), hi=np.array([np.inf, -1.0]))
    r = s.solve(p)
    assert r.status in (SolveStatus.INFEASIBLE, SolveStatus.FAILED) and r.solution is None


def test_solve_time_uses_the_injected_clock():
    ticks = iter(np.arange(0.0, 100.0, 0.25))
    mpc = TubeMPC(DMPCConfig(), clock=lambda: float(next(ticks)))
    xr, ur = windows(mpc.config, [0.0, 30.0, 0.0, 0.0], line(0, N, v=(30.0, 0.0)))
    assert mpc.step(xr[0], xr, ur).solve_time_s == 0.25


# -- conditioning, parameters, set Z ----------------------------------------------------------

def test_prestabilised_hessian_is_well_conditioned():
    mpc = TubeMPC(DMPCConfig())
    H_pre, H_naive = condensed_hessians(mpc.model, mpc.Q, mpc.R, mpc.tube.P, mpc.K, N)
    c_pre, c_naive = np.linalg.cond(H_pre), np.linalg.cond(H_naive)
    assert c_pre < 1e2 and c_naive > 1e3 * c_pre
    assert np.isclose(np.linalg.cond(mpc.qp_problem(*constrained_case(mpc.config)).H), c_pre)


def test_params_are_valid_and_map_to_the_default_config():
    table = ParamTable("dmpc", PARAMS)
    assert len(table) == len(PARAMS)
    assert DMPCConfig.from_params({}) == DMPCConfig()
    assert DMPCConfig.from_params({"DMPC_SOLVER": 1}).solver == SOLVER_NAMES[1] == "proxsuite"
    assert DMPCConfig.from_params({"DMPC_N": 7, "DMPC_REF_FF": 0}).n == 7


def test_reference_point_set_admits_a_straight_continuation_and_refuses_a_hook():
    mpc = TubeMPC(DMPCConfig())
    G, g = mpc.reference_point_set([30.0, 0.0], [0.0, 0.0])
    assert np.all(G @ np.array([60.0, 0.0]) <= g)
    assert np.all(G @ np.array([61.0, 0.5]) <= g)  # small acceleration
    assert np.any(G @ np.array([30.0, 30.0]) > g)  # 90 degree hook in one step
    assert np.any(G @ np.array([130.0, 0.0]) > g)  # too fast


def test_oversized_disturbance_set_is_refused():
    with pytest.raises(ValueError, match="tube too large"):
        TubeMPC(DMPCConfig(tube=TubeConfig(w_pos=5.0, w_vel=3.0)))


_ANY = st.floats(allow_nan=True, allow_infinity=True, width=64)
_MPC = TubeMPC(DMPCConfig(n=8))
_XR, _UR = windows(_MPC.config, [0.0, 30.0, 0.0, 0.0], line(0, 8, v=(30.0, 0.0)))


@settings(max_examples=60, deadline=None)
@given(st.lists(_ANY, min_size=4, max_size=4), st.floats(-1e4, 1e4), st.booleans())
def test_step_never_raises_and_always_commands_a_bounded_finite_input(x, shift, spoil_ref):
    ur = _UR.copy()
    if spoil_ref:
        ur[0, 0] = np.nan
    res = _MPC.step(np.array(x) + shift, _XR, ur)
    assert np.all(np.isfinite(res.applied_u)) and np.all(np.isfinite(res.x_hat))
    assert np.max(np.abs(res.applied_u)) <= _MPC.config.a_max + 1e-9
