"""The Matsuoka oscillator against a float64 SciPy reference and theory."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cpgevo.cpg import genome
from cpgevo.cpg import oscillator as osc
from cpgevo.errors import ConfigError


def reference(W, x0, v0, t_eval, tau_inner=1.2, tau_adapt=12.0, b=2.5, tonic=1.0):
    """Independent float64 integration of Eqs. (1)-(3) with DOP853."""
    W = np.asarray(W, np.float64)
    n = len(x0)

    def rhs(_, s):
        x, v = s[:n], s[n:]
        y = np.maximum(x, 0.0)
        dx = (-x - W @ y + tonic - b * v) / tau_inner
        dv = (-v + y) / tau_adapt
        return np.concatenate([dx, dv])

    sol = solve_ivp(
        rhs, (0.0, t_eval[-1]), np.concatenate([x0, v0]), method="DOP853",
        t_eval=t_eval, rtol=1e-11, atol=1e-12,
    )  # fmt: skip
    assert sol.success
    return sol.y[:n].T, sol.y[n:].T


def two_neuron_W(w):
    """Neurons 1 and 2 inhibit each other with weight w; the rest are uncoupled."""
    W = np.zeros((12, 12), np.float32)
    W[0, 1] = W[1, 0] = w
    return jnp.asarray(W)


def control_times(params, n_steps):
    return np.arange(1, n_steps + 1) * float(params.time_per_control_step)


@pytest.fixture(scope="module")
def sim400():
    return jax.jit(lambda W: osc.simulate(W, osc.default_params(), 400))


@pytest.mark.parametrize("which", ["two_neuron", "table_iv"])
def test_trajectory_matches_scipy(which, sim400):
    W = two_neuron_W(2.0) if which == "two_neuron" else genome.paper_weights()
    params = osc.default_params()
    y, final = sim400(jnp.asarray(W))
    x0 = np.asarray(osc.default_state().x, np.float64)
    t = control_times(params, 400)
    x_ref, v_ref = reference(W, x0, np.zeros(12), t)
    y_ref = np.maximum(x_ref, 0.0)
    # 400 control steps = 96 time units = about 4 periods, float32 RK4 dt = 0.08.
    np.testing.assert_allclose(np.asarray(y), y_ref, atol=2e-3)
    np.testing.assert_allclose(np.asarray(final.v), v_ref[-1], atol=2e-3)
    # The period from our trajectory equals the reference's.
    p_ours = osc.measure_period(np.asarray(y)[:, 0] - np.asarray(y)[:, 1], discard=0.2)
    p_ref = osc.measure_period(y_ref[:, 0] - y_ref[:, 1], discard=0.2)
    assert np.isfinite(p_ref)
    assert p_ours == pytest.approx(p_ref, rel=5e-3)


def _order(method, hs, t_end=1.2):
    """Observed convergence order on a smooth trajectory (every x stays > 0)."""
    W = 0.1 * genome.paper_weights().astype(np.float64)
    x0, v0 = np.full(12, 0.5), np.zeros(12)
    x_ref, v_ref = reference(W, x0, v0, np.array([t_end]))
    errors = []
    with jax.enable_x64(True):
        for h in hs:
            params = osc.OscillatorParams(
                tau_inner=jnp.float64(1.2), tau_adapt=jnp.float64(12.0),
                b=jnp.float64(2.5), tonic=jnp.float64(1.0), dt=jnp.float64(h),
                n_substeps=int(round(t_end / h)), method=method,
            )  # fmt: skip
            state = osc.OscillatorState(jnp.asarray(x0), jnp.asarray(v0))
            _, final = osc.simulate(jnp.asarray(W), params, 1, state)
            assert np.all(np.asarray(final.x) > 0)
            err = np.concatenate([final.x - x_ref[-1], final.v - v_ref[-1]])
            errors.append(np.abs(err).max())
    errors = np.array(errors)
    return np.log2(errors[:-1] / errors[1:])


def test_rk4_converges_at_order_4():
    orders = _order("rk4", [0.2, 0.1, 0.05, 0.025])
    assert np.all(orders > 3.7) and np.all(orders < 4.3), orders


def test_euler_converges_at_order_1():
    orders = _order("euler", [0.02, 0.01, 0.005, 0.0025])
    assert np.all(orders > 0.9) and np.all(orders < 1.1), orders


def _ptp_late(W, params, n=3000):
    y, _ = jax.jit(lambda W: osc.simulate(W, params, n))(jnp.asarray(W))
    y = np.asarray(y)
    return np.ptp(y[n // 2 :], axis=0), y


def test_matsuoka_conditions_two_neurons():
    # Matsuoka (1985): two mutually inhibiting neurons oscillate when
    # 1 + tau_inner / tau_adapt < w < 1 + b, i.e. 1.1 < w < 3.5 here.
    params = osc.default_params()
    ptp_osc, y = _ptp_late(two_neuron_W(2.0), params)
    assert ptp_osc[0] > 0.1 and ptp_osc[1] > 0.1
    period = osc.measure_period(y[:, 0] - y[:, 1])
    assert np.isfinite(period)
    ptp_weak, _ = _ptp_late(two_neuron_W(0.8), params)
    assert ptp_weak[:2].max() < 1e-4  # below the lower bound: settles
    ptp_strong, y = _ptp_late(two_neuron_W(4.5), params)
    assert ptp_strong[:2].max() < 1e-4  # above 1 + b: one neuron wins
    assert y[-1, 0] > 0.1 and y[-1, 1] == 0.0


def test_table_iv_oscillates_in_antiphase():
    from cpgevo.cpg import gait

    params = osc.default_params()
    ptp, y = _ptp_late(genome.paper_weights(), params)
    theta = np.asarray(gait.oscillator_angles(y, np.asarray(genome.PAPER_GAINS)))
    dt = osc.CONTROL_PERIOD_S
    period_units = osc.measure_period(theta[:, 0]) * float(params.time_per_control_step)
    # docs/decisions.md, Table II note: a period of about 23 oscillator time units.
    assert 21.0 < period_units < 25.0
    period_s = osc.measure_period(theta[:, 0], dt)
    assert 0.6 < period_s < 1.2  # the documented gait-cycle range
    for left, right in ((0, 2), (1, 3), (4, 5)):
        assert osc.phase_lag(theta[:, left], theta[:, right], dt) == pytest.approx(
            0.5, abs=0.03
        )
    # Table II note: peak-to-peak y_{2n+1} - y_{2n+2}, hips 0.26 and 0.19, knees 0.18.
    d = y[1500:, 0::2] - y[1500:, 1::2]
    np.testing.assert_allclose(
        np.ptp(d, axis=0), [0.26, 0.19, 0.26, 0.19, 0.18, 0.18], atol=0.02
    )


def test_table_iv_settles_with_time_constants_swapped():
    params = osc.default_params().replace(tau_inner=12.0, tau_adapt=1.2)
    ptp, _ = _ptp_late(genome.paper_weights(), params)
    assert ptp.max() < 1e-4


def test_jit_equals_eager_and_vmap_equals_loop(rng):
    params = osc.default_params()
    genes = genome.sample(jax.random.key(1), 4)
    Ws, _ = genome.decode(genes)
    eager = [osc.simulate(W, params, 50)[0] for W in Ws]
    jitted = jax.jit(lambda W: osc.simulate(W, params, 50)[0])
    for W, e in zip(Ws, eager, strict=True):
        np.testing.assert_allclose(jitted(W), e, rtol=1e-5, atol=1e-6)
    batched = jax.jit(jax.vmap(lambda W: osc.simulate(W, params, 50)[0]))(Ws)
    np.testing.assert_allclose(batched, np.stack(eager), rtol=1e-5, atol=1e-6)
    # vmap over params and initial states too.
    taus = jnp.array([1.0, 1.2, 1.4, 1.6])
    states = osc.OscillatorState(
        x=jnp.asarray(rng.uniform(0, 0.2, (4, 12)), jnp.float32), v=jnp.zeros((4, 12))
    )
    vm = jax.vmap(
        lambda W, tau, s: osc.simulate(W, params.replace(tau_inner=tau), 50, s)[0]
    )
    out = vm(Ws, taus, states)
    for i in range(4):
        s = osc.OscillatorState(states.x[i], states.v[i])
        ref = osc.simulate(Ws[i], params.replace(tau_inner=taus[i]), 50, s)[0]
        np.testing.assert_allclose(out[i], ref, rtol=1e-5, atol=1e-6)


def test_euler_and_rk4_agree_at_small_step():
    W = jnp.asarray(genome.paper_weights())
    a = osc.simulate(
        W, osc.OscillatorParams(dt=0.002, n_substeps=120, method="euler"), 20
    )[0]
    b = osc.simulate(W, osc.default_params(), 20)[0]
    np.testing.assert_allclose(a, b, atol=5e-3)


@pytest.mark.parametrize(
    "kwargs, n_steps, match",
    [
        ({"tau_inner": 0.0}, 10, "tau_inner"),
        ({"tau_adapt": -1.0}, 10, "tau_adapt"),
        ({"dt": 0.0}, 10, "dt"),
        ({"dt": float("nan")}, 10, "dt"),
        ({"b": float("inf")}, 10, "b"),
        ({"n_substeps": 0}, 10, "n_substeps"),
        ({"method": "rk45"}, 10, "method"),
        ({}, 0, "n_steps"),
    ],
)
def test_bad_input_names_the_argument(kwargs, n_steps, match):
    params = osc.default_params().replace(**kwargs)
    with pytest.raises(ConfigError, match=match):
        osc.simulate(jnp.asarray(genome.paper_weights()), params, n_steps)


def test_bad_shapes_raise():
    params = osc.default_params()
    with pytest.raises(ValueError, match="W"):
        osc.simulate(jnp.zeros((12, 11)), params, 5)
    bad = osc.OscillatorState(jnp.zeros(11), jnp.zeros(11))
    with pytest.raises(ValueError, match="state0"):
        osc.simulate(jnp.zeros((12, 12)), params, 5, bad)
