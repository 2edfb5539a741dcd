"""State/input reference layer, eqs. (13)-(14) of Ariola et al. (2016).

From the window of reference points z~(t..t+N) it produces the reference states x~(t..t+N) and
inputs u~(t..t+N-1) of the nominal model by running the integral-action tracking law (14),
``u~ = K~x x~ + K~e e~``, on the augmented system (13)::

    [x~(t+1)]   [ A  0] [x~(t)]   [B]          [0]
    [e~(t+1)] = [-C  I] [e~(t)] + [0] u~(t) +  [I] z~

K~ = [K~x K~e] is the LQ gain of (A_aug, B_aug).

Two choices, both documented in docs/dmpc.md:

* Index. The printed (13) feeds z~(t+1) against C x~(t), which makes the reference state lead
  the waypoints by one outer step (V*tau, about 30 m) and breaks the time-indexed collision
  constraints of the reference generator. We feed the point of the state's own time: the error
  integrated at step t is z~(t) - C x~(t).
* Feedforward. (14) alone has one integrator in the loop, so it follows a constant-speed line
  with a constant lag. With ``feedforward=True`` (default) the law acts on the deviation from the
  finite-difference trajectory of the points, ``x_ff = [z~(t), (z~(t+1) - z~(t))/tau]``,
  ``u_ff = (v_ff(t+1) - v_ff(t))/tau``: ``u~ = u_ff + K~x (x~ - x_ff) + K~e e~``. On a straight
  line at constant speed x~ = x_ff exactly, so the steady-state error is zero. With
  ``feedforward=False`` it is the paper's law verbatim.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from autopilot.dmpc.model import NU, NX, NZ, FloatArray, NominalModel, dlqr
from autopilot.params import Param

PARAMS = (
    Param("DMPC_RQ_POS", 1.0, "1/m^2", 1e-6, 1e6,
          "Reference layer LQ: weight on reference position"),
    Param("DMPC_RQ_VEL", 2.0, "s^2/m^2", 0.0, 1e6,
          "Reference layer LQ: weight on reference velocity"),
    Param("DMPC_RQ_INT", 0.05, "1/m^2", 1e-9, 1e6,
          "Reference layer LQ: weight on the integral of the position error e~"),
    Param("DMPC_RR", 8.0, "s^4/m^2", 1e-6, 1e6,
          "Reference layer LQ: weight on the reference acceleration u~"),
    Param("DMPC_REF_FF", 1, "", 0, 1,
          "Reference layer: 1 adds finite-difference feedforward (zero error on lines), "
          "0 is the paper's law (14) alone", int),
)


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    """Weights of the reference layer's LQ design (see :data:`PARAMS`)."""

    q_pos: float = 1.0
    q_vel: float = 2.0
    q_int: float = 0.05
    r: float = 8.0
    feedforward: bool = True


@dataclass(frozen=True, slots=True)
class ReferenceGain:
    """``K~ = [Kx Ke]`` and the augmented matrices of (13)."""

    Kx: FloatArray
    Ke: FloatArray
    A_aug: FloatArray
    B_aug: FloatArray


def augmented_system(model: NominalModel) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(A_aug, B_aug, E_aug)`` of (13), state ``[x~; e~]`` (6), input u~, exogenous z~."""
    A_aug = np.block([[model.A, np.zeros((NX, NZ))], [-model.C, np.eye(NZ)]])
    B_aug = np.vstack([model.B, np.zeros((NZ, NU))])
    E_aug = np.vstack([np.zeros((NX, NZ)), np.eye(NZ)])
    return A_aug, B_aug, E_aug


def reference_gain(model: NominalModel, cfg: ReferenceConfig) -> ReferenceGain:
    """LQ gain of the augmented system (13); (A, B) reachable without zeros at 1 makes it exist."""
    A_aug, B_aug, _ = augmented_system(model)
    Qa = np.diag([cfg.q_pos, cfg.q_vel, cfg.q_pos, cfg.q_vel, cfg.q_int, cfg.q_int])
    K, _ = dlqr(A_aug, B_aug, Qa, cfg.r * np.eye(NU))
    return ReferenceGain(Kx=K[:, :NX], Ke=K[:, NX:], A_aug=A_aug, B_aug=B_aug)


@dataclass(frozen=True, slots=True)
class ReferenceState:
    """The layer's state between outer steps: x~(t) and e~(t)."""

    x: FloatArray
    e: FloatArray

    @staticmethod
    def at(x0: ArrayLike) -> ReferenceState:
        """Start the reference at the state ``x0`` with a zero integral."""
        return ReferenceState(x=np.asarray(x0, dtype=float).reshape(NX).copy(), e=np.zeros(NZ))


@dataclass(frozen=True, slots=True)
class ReferenceWindow:
    """Output of one step: the MPC's reference window and the layer's next state.

    Attributes
    ----------
    x : ndarray
        x~(t..t+N), shape (N+1, 4).
    u : ndarray
        u~(t..t+N-1), shape (N, 2).
    next_state : ReferenceState
        (x~(t+1), e~(t+1)), the state to start the next outer step from.
    source : ndarray or None
        See below.
    """

    x: FloatArray
    u: FloatArray
    next_state: ReferenceState
    source: FloatArray | None = None
    """``[x~(t); e~(t); vec z]``, the input of :meth:`StateReference.window_map` that gave the
    window (None when the loop of (13)-(14) made it)."""


def reference_window(
    model: NominalModel,
    gain: ReferenceGain,
    state: ReferenceState,
    z: ArrayLike,
    feedforward: bool = True,
) -> ReferenceWindow:
    """Run (13)-(14) over the window of points ``z`` = z~(t..t+N), shape (N+1, 2).

    Pure: the caller keeps ``next_state`` (or uses :class:`StateReference`).
    """
    zz = np.asarray(z, dtype=float)
    if zz.ndim != 2 or zz.shape[1] != NZ or zz.shape[0] < 2:
        raise ValueError(f"z must have shape (N+1, 2) with N >= 1, got {zz.shape}")
    n = zz.shape[0] - 1
    tau = model.tau
    if feedforward:
        v = np.diff(zz, axis=0) / tau  # segment velocities, v[j] for z[j] -> z[j+1]
        v = np.vstack([v, v[-1:]])  # hold the last one: no information beyond the window
        x_ff = np.zeros((n + 1, NX))
        x_ff[:, 0], x_ff[:, 1], x_ff[:, 2], x_ff[:, 3] = zz[:, 0], v[:, 0], zz[:, 1], v[:, 1]
        u_ff = np.diff(v, axis=0) / tau
    xs = np.zeros((n + 1, NX))
    us = np.zeros((n, NU))
    x, e = state.x.astype(float).copy(), state.e.astype(float).copy()
    xs[0] = x
    e1 = e
    for j in range(n):
        if feedforward:
            u = u_ff[j] + gain.Kx @ (x - x_ff[j]) + gain.Ke @ e
        else:
            u = gain.Kx @ x + gain.Ke @ e
        e = e + zz[j] - model.C @ x
        x = model.A @ x + model.B @ u
        us[j], xs[j + 1] = u, x
        if j == 0:
            e1 = e
    return ReferenceWindow(x=xs, u=us, next_state=ReferenceState(x=xs[1].copy(), e=e1.copy()))


def reference_window_map(
    model: NominalModel, gain: ReferenceGain, n: int, feedforward: bool = True
) -> FloatArray:
    """:func:`reference_window` over ``n`` steps as one matrix.

    (13)-(14) are linear without a constant term, so ``[vec x~(t..t+N); vec u~(t..t+N-1);
    e~(t+1)] = M [x~(t); e~(t); vec z~(t..t+N)]``. Built column by column from
    :func:`reference_window` on unit inputs: one product per step instead of ``N`` small
    ones (about 160 -> 10 us at N = 20), equal up to rounding.
    """
    n_in = NX + NZ + NZ * (n + 1)
    cols = []
    for k in range(n_in):
        s = np.zeros(n_in)
        s[k] = 1.0
        w = reference_window(model, gain, ReferenceState(x=s[:NX], e=s[NX:NX + NZ]),
                             s[NX + NZ:].reshape(n + 1, NZ), feedforward)
        cols.append(np.concatenate([w.x.reshape(-1), w.u.reshape(-1), w.next_state.e]))
    return np.ascontiguousarray(np.column_stack(cols))


class StateReference:
    """The reference layer with its state kept between outer steps.

    Parameters
    ----------
    model : NominalModel
        Nominal model (11)-(12).
    cfg : ReferenceConfig
        LQ weights and the feedforward switch.
    x0 : array_like
        Initial reference state (usually the aircraft's measured state).
    n : int, optional
        The window's length N, when known: its matrix is built at once.
    """

    def __init__(self, model: NominalModel, cfg: ReferenceConfig, x0: ArrayLike,
                 n: int | None = None) -> None:
        self.model = model
        self.cfg = cfg
        self.gain = reference_gain(model, cfg)
        self.state = ReferenceState.at(x0)
        self._maps: dict[int, FloatArray] = {}
        """:func:`reference_window_map` by window length."""
        if n is not None:  # built now, not in the first step (it takes a few ms)
            self._maps[n] = reference_window_map(model, self.gain, n, cfg.feedforward)

    def reset(self, x0: ArrayLike) -> None:
        """Restart the reference at ``x0`` with a zero integral."""
        self.state = ReferenceState.at(x0)

    def window_map(self, n: int) -> FloatArray:
        """:func:`reference_window_map` for windows of ``n`` steps (made once)."""
        M = self._maps.get(n)
        if M is None:
            M = self._maps[n] = reference_window_map(self.model, self.gain, n,
                                                     self.cfg.feedforward)
        return M

    def step(self, z: ArrayLike) -> ReferenceWindow:
        """Produce the window for z~(t..t+N) and advance the state by one outer step."""
        zz = np.asarray(z, dtype=float)
        s = np.concatenate([self.state.x, self.state.e, zz.reshape(-1)])
        # One sum settles finiteness unless a NaN or inf is there (or finite values overflow).
        if zz.ndim != 2 or zz.shape[1] != NZ or zz.shape[0] < 2 or not (
                math.isfinite(float(s.sum())) or bool(np.isfinite(s).all())):
            # The loop: it checks the shape, and keeps a NaN to the outputs it reaches (in the
            # product it would reach every one).
            out = reference_window(self.model, self.gain, self.state, zz, self.cfg.feedforward)
        else:
            n = zz.shape[0] - 1
            y = self.window_map(n) @ s
            xs = y[:NX * (n + 1)].reshape(n + 1, NX)
            us = y[NX * (n + 1):NX * (n + 1) + NU * n].reshape(n, NU)
            out = ReferenceWindow(x=xs, u=us,
                                  next_state=ReferenceState(x=xs[1].copy(), e=y[-NZ:].copy()),
                                  source=s)
        self.state = out.next_state
        return out
