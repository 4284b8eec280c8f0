"""The Matsuoka neural oscillator of the paper's Eqs. (1)-(3).

For each neuron i of the 12::

    tau_inner dx_i/dt = -x_i - sum_j W[i, j] y_j + tonic - b v_i     (Eq. 1)
    tau_adapt dv_i/dt = -v_i + y_i                                   (Eq. 2)
    y_i = max(x_i, 0)                                                (Eq. 3)

``W[..., i, j]`` is the weight from neuron j to neuron i (destination rows,
source columns); positive weights inhibit. The paper prints Eq. (1) with
``+x_i``, which diverges; Matsuoka's form with ``-x_i`` is used
(docs/decisions.md, reading note 1).
The paper's Table II lists ``tau = 12.0, tau' = 1.2``; only the assignment
``tau_inner = 1.2`` (the paper's tau_i, inner state) and ``tau_adapt = 12.0``
(the paper's tau_r, adaptation) makes the Table IV network oscillate.

Time. Oscillator time is dimensionless; one 0.01 s control cycle advances it by
``n_substeps * dt``. The defaults (3 RK4 substeps of 0.08) advance 0.24 units
per control cycle; the Table IV network's period of about 23 units then maps to
a gait cycle of about 0.96 s, a pace a 0.5 m robot can follow
(docs/decisions.md).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.errors import ConfigError

N_NEURONS = 12
CONTROL_PERIOD_S = 0.01  # Table II, "time cycle"
METHODS = ("rk4", "euler")


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["tau_inner", "tau_adapt", "b", "tonic", "dt"],
    meta_fields=["n_substeps", "method"],
)
@dataclasses.dataclass(frozen=True)
class OscillatorParams:
    """Oscillator constants (Table II) and the integrator.

    Attributes:
      tau_inner: time constant of the inner state x (the paper's tau_i), 1.2.
      tau_adapt: time constant of the adaptation v (the paper's tau_r), 12.0.
      b: self-inhibition coefficient, 2.5.
      tonic: the constant external input S_i, the same for every neuron, 1.0.
      dt: integration step, in oscillator time units.
      n_substeps: integration steps per 0.01 s control cycle (static).
      method: ``"rk4"`` (default) or ``"euler"`` (static).
    """

    tau_inner: float | jax.Array = 1.2
    tau_adapt: float | jax.Array = 12.0
    b: float | jax.Array = 2.5
    tonic: float | jax.Array = 1.0
    dt: float | jax.Array = 0.08
    n_substeps: int = 3
    method: str = "rk4"

    def replace(self, **changes) -> OscillatorParams:
        return dataclasses.replace(self, **changes)

    @property
    def time_per_control_step(self):
        """Oscillator time units advanced by one 0.01 s control cycle."""
        return self.dt * self.n_substeps


@partial(jax.tree_util.register_dataclass, data_fields=["x", "v"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class OscillatorState:
    """Inner states ``x[..., 12]`` and adaptation states ``v[..., 12]``."""

    x: jax.Array
    v: jax.Array

    def replace(self, **changes) -> OscillatorState:
        return dataclasses.replace(self, **changes)


def default_params() -> OscillatorParams:
    return OscillatorParams()


# The left leg's flexors (neurons 1, 3, 9) and the right leg's extensors
# (neurons 6, 8, 12) start slightly excited: a leg-symmetric network started
# leg-symmetric stays symmetric, and this seed starts it in anti-phase.
_X0 = np.zeros(N_NEURONS, np.float32)
_X0[[0, 2, 8, 5, 7, 11]] = 0.1


def default_state() -> OscillatorState:
    """The documented, deterministic initial state (breaks left/right symmetry)."""
    return OscillatorState(x=jnp.asarray(_X0), v=jnp.zeros(N_NEURONS, jnp.float32))


def output(x: jax.Array) -> jax.Array:
    """Eq. (3): ``y = max(x, 0)``."""
    return jnp.maximum(x, 0.0)


def derivatives(W, params: OscillatorParams, x, v):
    """Right-hand side of Eqs. (1)-(2) for one network.

    Args:
      W: weights ``[12, 12]``, destination rows.
      params: the constants.
      x, v: states ``[12]``.

    Returns:
      ``(dx/dt, dv/dt)``, each ``[12]``.
    """
    y = output(x)
    dx = (-x - W @ y + params.tonic - params.b * v) / params.tau_inner
    dv = (-v + y) / params.tau_adapt
    return dx, dv


def _rk4(W, params, x, v):
    h = params.dt
    k1x, k1v = derivatives(W, params, x, v)
    k2x, k2v = derivatives(W, params, x + 0.5 * h * k1x, v + 0.5 * h * k1v)
    k3x, k3v = derivatives(W, params, x + 0.5 * h * k2x, v + 0.5 * h * k2v)
    k4x, k4v = derivatives(W, params, x + h * k3x, v + h * k3v)
    x = x + (h / 6.0) * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
    v = v + (h / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return x, v


def _euler(W, params, x, v):
    dx, dv = derivatives(W, params, x, v)
    return x + params.dt * dx, v + params.dt * dv


def integrate_step(W, params: OscillatorParams, state: OscillatorState):
    """One integration step of size ``params.dt``."""
    step = _rk4 if params.method == "rk4" else _euler
    x, v = step(W, params, state.x, state.v)
    return OscillatorState(x=x, v=v)


def step_control(W, params: OscillatorParams, state: OscillatorState):
    """Advance one 0.01 s control cycle (``n_substeps`` integration steps).

    The substeps run in an inner ``lax.fori_loop``: in a probe this compiled
    to the fastest and most robust code of the forms tried (docs/benchmarks.md).

    Returns:
      ``(state, y[12])`` with the outputs after the cycle.
    """
    _check_static(params)
    state = jax.lax.fori_loop(
        0, params.n_substeps, lambda _, s: integrate_step(W, params, s), state
    )
    return state, output(state.x)


def simulate(W, params: OscillatorParams, n_steps: int, state0=None):
    """Run ``n_steps`` control cycles.

    Args:
      W: weights ``[12, 12]``.
      params: the constants and integrator.
      n_steps: number of 0.01 s control cycles (static).
      state0: initial state, ``default_state()`` if None.

    Returns:
      ``(y[n_steps, 12], final_state)``: the outputs after each cycle.

    Vectorise over networks with ``jax.vmap`` (over W, params and state0).
    """
    if state0 is None:
        state0 = default_state()
    validate(W, params, n_steps, state0)

    def body(state, _):
        state, y = step_control(W, params, state)
        return state, y

    final, ys = jax.lax.scan(body, state0, None, length=n_steps)
    return ys, final


def _check_static(params: OscillatorParams) -> None:
    if params.method not in METHODS:
        raise ConfigError(f"method must be one of {METHODS}, got {params.method!r}")
    if not isinstance(params.n_substeps, int | np.integer) or params.n_substeps < 1:
        raise ConfigError(
            f"n_substeps must be an integer >= 1, got {params.n_substeps!r}"
        )


def _concrete(value):
    """``value`` as a numpy array, or None while it is being traced."""
    try:
        return np.asarray(value)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def validate(W, params: OscillatorParams, n_steps: int, state0=None) -> None:
    """Check shapes and ranges; raises ``ConfigError`` naming the argument.

    Value checks run only on concrete (eager) inputs; under ``jit`` only the
    shapes are checked.
    """
    _check_static(params)
    if jnp.shape(W)[-2:] != (N_NEURONS, N_NEURONS):
        raise ConfigError(f"W must have shape [..., 12, 12], got {jnp.shape(W)}")
    if not isinstance(n_steps, int | np.integer) or n_steps < 1:
        raise ConfigError(f"n_steps must be a positive integer, got {n_steps!r}")
    if state0 is not None:
        for name in ("x", "v"):
            shape = jnp.shape(getattr(state0, name))
            if shape[-1:] != (N_NEURONS,):
                raise ConfigError(
                    f"state0.{name} must have shape [..., 12], got {shape}"
                )
    validate_params(params)


def validate_params(params: OscillatorParams) -> None:
    """Check the constants and the integrator; raises ``ConfigError`` naming the
    field (``dt must be > 0 ...``). Values are checked only when concrete."""
    _check_static(params)
    for name in ("tau_inner", "tau_adapt", "dt"):
        value = _concrete(getattr(params, name))
        if value is not None and not (np.all(np.isfinite(value)) and np.all(value > 0)):
            raise ConfigError(f"{name} must be > 0 and finite, got {value}")
    b = _concrete(params.b)
    if b is not None and not (np.all(np.isfinite(b)) and np.all(b >= 0)):
        raise ConfigError(f"b must be >= 0 and finite, got {b}")
    tonic = _concrete(params.tonic)
    if tonic is not None and not np.all(np.isfinite(tonic)):
        raise ConfigError(f"tonic must be finite, got {tonic}")


def rising_crossings(signal: np.ndarray, dt: float = 1.0) -> np.ndarray:
    """Times of the upward crossings of ``signal`` through its mean (numpy).

    Linear interpolation between samples; ``signal`` is 1-D, sampled every dt.
    """
    s = np.asarray(signal, np.float64)
    s = s - s.mean()
    idx = np.nonzero((s[:-1] < 0) & (s[1:] >= 0))[0]
    frac = -s[idx] / (s[idx + 1] - s[idx])
    return (idx + frac) * dt


def measure_period(signal: np.ndarray, dt: float = 1.0, discard: float = 0.5):
    """Median period of a signal from its rising mean crossings (numpy).

    The first ``discard`` fraction of the signal (the transient) is ignored.
    Returns NaN when fewer than three crossings remain (no oscillation).
    """
    s = np.asarray(signal, np.float64)
    s = s[int(len(s) * discard) :]
    if np.ptp(s) < 1e-6:
        return float("nan")
    t = rising_crossings(s, dt)
    if len(t) < 3:
        return float("nan")
    return float(np.median(np.diff(t)))


def phase_lag(a: np.ndarray, b: np.ndarray, dt: float = 1.0, discard: float = 0.5):
    """Lag of ``b`` behind ``a`` as a fraction of ``a``'s period, in [0, 1).

    0.5 is anti-phase. NaN when ``a`` does not oscillate.
    """
    a = np.asarray(a, np.float64)[int(len(a) * discard) :]
    b = np.asarray(b, np.float64)[int(len(b) * discard) :]
    period = measure_period(a, dt, discard=0.0)
    ta, tb = rising_crossings(a, dt), rising_crossings(b, dt)
    if not np.isfinite(period) or len(tb) == 0:
        return float("nan")
    lags = [(tb[tb >= t][0] - t) / period for t in ta if np.any(tb >= t)]
    return float(np.median(np.mod(lags, 1.0)))
