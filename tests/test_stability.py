"""Tests of the Poincare / cobweb analysis (Section V.B)."""

import numpy as np
import pytest

from cpgevo.errors import ConfigError
from cpgevo.measure import stability

DT = 0.01
PERIOD = 0.93  # s, not a multiple of DT: crossings fall between samples


def _affine_samples(a, s, x0, n, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    x = [x0]
    for _ in range(n - 1):
        x.append(a + s * (x[-1] - a) + noise * rng.standard_normal())
    return np.asarray(x)


def _continuous(samples, wobble=0.05):
    """A tilt signal equal to samples[n] at the n-th upward zero crossing of
    sin(2 pi t / PERIOD), with a within-cycle oscillation that vanishes there.
    """
    n = samples.shape[0]
    t = np.arange(0.0, (n - 1) * PERIOD + 0.5 * PERIOD, DT)
    phase = np.sin(2 * np.pi * t / PERIOD)
    base = np.interp(t, PERIOD * np.arange(n), samples)
    return t, phase, base + wobble * np.sin(2 * np.pi * t / PERIOD)


def test_section_recovers_the_samples():
    x = _affine_samples(0.138, 0.6, 0.4, 12)
    _, phase, tilt = _continuous(x)
    sec = stability.poincare_section(tilt, phase, DT)
    # The crossing at t = 0 is the first sample, not an upward crossing
    # between two samples; the rest are found.
    np.testing.assert_allclose(sec.times, PERIOD * np.arange(1, 12), atol=1e-3)
    np.testing.assert_allclose(sec.values, x[1:], atol=2e-4)
    assert np.all(sec.segment == 0)


def test_stable_fixed_point_noise_free():
    a, s = 0.138, -0.5
    x = _affine_samples(a, s, 0.45, 14)
    _, phase, tilt = _continuous(x)
    sec = stability.poincare_section(tilt, phase, DT)
    fit = stability.fit_fixed_point(*stability.return_map(sec), near_fraction=1.0)
    assert fit.stable
    assert abs(fit.point - a) < 2e-3
    assert abs(fit.slope - s) < 0.02


def test_stable_fixed_point_with_noise_near_fraction():
    a, s = 0.138, 0.6
    x = _affine_samples(a, s, 0.3, 2000, noise=0.02, seed=1)
    _, phase, tilt = _continuous(x, wobble=0.1)
    sec = stability.poincare_section(tilt, phase, DT)
    pairs = stability.return_map(sec)
    # All pairs: slope standard error about 0.02 here.
    fit_all = stability.fit_fixed_point(*pairs, near_fraction=1.0)
    assert abs(fit_all.slope - s) < 0.06
    assert abs(fit_all.point - a) < 0.005
    # The nearest half: a smaller spread of x_n, about 0.07 standard error.
    fit = stability.fit_fixed_point(*pairs)
    assert fit.stable
    assert fit.n_pairs == pytest.approx(0.5 * 1998, abs=2)
    assert abs(fit.point - a) < 0.005
    assert abs(fit.slope - s) < 0.2
    assert fit.rms_residual == pytest.approx(0.02, rel=0.1)


def test_unstable_fixed_point_is_flagged():
    a, s = 0.1, 1.3
    x = _affine_samples(a, s, a + 0.01, 12)
    _, phase, tilt = _continuous(x)
    sec = stability.poincare_section(tilt, phase, DT)
    fit = stability.fit_fixed_point(*stability.return_map(sec))
    assert not fit.stable
    assert abs(fit.slope - s) < 0.02
    assert abs(fit.point - a) < 2e-3


def test_falls_split_segments_and_pairs():
    x = _affine_samples(0.0, 0.5, 0.2, 10)
    t, phase, tilt = _continuous(x)
    valid = np.ones_like(t, bool)
    fall = (t > 4.2 * PERIOD) & (t < 4.6 * PERIOD)  # no crossing inside
    valid[fall] = False
    sec = stability.poincare_section(tilt, phase, DT, valid=valid)
    assert sec.values.shape == (9,)
    assert list(sec.segment[:4]) == [0, 0, 0, 0]
    assert len(set(sec.segment[4:].tolist())) == 1
    assert sec.segment[4] > 0
    x_n, x_next = stability.return_map(sec)
    assert x_n.shape == (7,)  # 8 consecutive pairs minus the one across the fall
    assert not np.any(
        np.isclose(x_n, sec.values[3]) & np.isclose(x_next, sec.values[4])
    )


def test_multi_axis_section():
    x = _affine_samples(0.1, 0.5, 0.3, 8)
    _, phase, tilt = _continuous(x)
    both = np.stack([tilt, -tilt], axis=1)
    sec = stability.poincare_section(both, phase, DT)
    assert sec.values.shape == (7, 2)
    np.testing.assert_allclose(sec.values[:, 1], -sec.values[:, 0])


def test_no_spread_gives_nan_slope():
    fit = stability.fit_fixed_point(np.full(6, 0.2), np.full(6, 0.2))
    assert fit.point == pytest.approx(0.2)
    assert np.isnan(fit.slope) and not fit.stable


def test_cobweb():
    web = stability.cobweb([0.4, 0.2, 0.3])
    np.testing.assert_allclose(
        web, [[0.4, 0.4], [0.4, 0.2], [0.2, 0.2], [0.2, 0.3], [0.3, 0.3]]
    )


def test_learning_time_and_steady_tilt():
    falls = np.zeros(3000, bool)
    falls[[500, 1200, 2100]] = True
    assert stability.learning_time(falls, DT) == pytest.approx(21.0)
    np.testing.assert_allclose(stability.fall_times(falls, DT), [5.0, 12.0, 21.0])
    assert stability.learning_time(np.zeros(10, bool), DT) == 0.0
    t = np.arange(3000) * DT
    tilt = np.stack([0.138 + 0.05 * np.sin(2 * np.pi * t), -0.02 + 0 * t], axis=1)
    st = stability.steady_tilt(tilt, DT, window_s=5.0, falls=falls)
    np.testing.assert_allclose(st["mean"], [0.138, -0.02], atol=1e-3)
    np.testing.assert_allclose(st["mean_abs"], [0.138, 0.02], atol=1e-3)
    assert st["falls_in_window"] == 0
    assert st["window_s"] == pytest.approx(5.0)
    assert stability.steady_tilt(tilt, DT, 10.0, falls)["falls_in_window"] == 1


def test_bad_inputs_raise_config_errors():
    with pytest.raises(ConfigError):
        stability.poincare_section(np.zeros(5), np.zeros(4), DT)
    with pytest.raises(ConfigError):
        stability.poincare_section(np.zeros(5), np.zeros(5), 0.0)
    with pytest.raises(ConfigError):
        stability.fit_fixed_point(np.zeros(2), np.zeros(2))
    with pytest.raises(ConfigError):
        stability.fit_fixed_point(np.arange(5.0), np.arange(5.0), near_fraction=0.0)
    with pytest.raises(ConfigError):
        stability.steady_tilt(np.zeros(5), DT, 0.0)


def test_figures_are_written(tmp_path):
    from cpgevo.plots import balance as balance_plots

    x = _affine_samples(0.138, 0.6, 0.3, 30, noise=0.01)
    t, phase, tilt = _continuous(x)
    tilt2 = np.stack([tilt, 0.5 * tilt], axis=1)
    gyro = np.gradient(tilt2, DT, axis=0)
    sec = stability.poincare_section(tilt, phase, DT)
    rate_sec = stability.poincare_section(gyro[:, 0], phase, DT)
    pairs = stability.return_map(sec)
    fit = stability.fit_fixed_point(*pairs)
    paths = [
        balance_plots.plot_learning_signals(
            t, gyro, tilt2, tmp_path / "fig10.png", fall_times=[3.0], learning_time=3.0
        ),
        balance_plots.plot_poincare(
            tilt,
            gyro[:, 0],
            sec.values,
            *pairs,
            fit,
            tmp_path / "fig11a.png",
            section_rates=rate_sec.values,
        ),  # fmt: skip
        balance_plots.plot_cobweb(sec.values, fit, tmp_path / "sub" / "fig11b.png"),
    ]
    for p in paths:
        assert p.is_file() and p.stat().st_size > 10_000
