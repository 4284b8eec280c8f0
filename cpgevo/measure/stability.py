"""The stability analysis of the paper's Section V.B (Figs. 10 and 11), numpy.

* **Poincare section.** The body tilt is sampled once per gait cycle, where a
  phase signal of the gait (default: the left hip pitch command) crosses zero
  upwards; both the crossing time and the tilt are linearly interpolated
  between the two control cycles around the crossing.
* **Return map.** Consecutive samples ``(x_n, x_{n+1})``; pairs never span a
  fall (each fall starts a new segment).
* **Fixed point and slope.** ``x_{n+1} = c + s x_n`` fitted by least squares,
  first on all pairs, then again on the pairs whose ``x_n`` lie nearest to the
  fitted fixed point ``x* = c / (1 - s)``. ``|s| < 1`` is a stable fixed point
  (the paper's Fig. 11 argument).
* **Cobweb.** The staircase ``(x_0, x_0) -> (x_0, x_1) -> (x_1, x_1) -> ...``.
* **Learning time.** The time of the last fall (the paper: 21 s).
* **Steady tilt.** Mean tilt and mean |tilt| over the last ``window_s``
  seconds of a run (the paper: 0.138 rad while walking); the fixed point of
  the return map is a second estimate of the same quantity.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cpgevo.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class PoincareSection:
    """Samples of a signal at the upward zero crossings of a phase signal.

    Attributes:
      times: [N] crossing times in s.
      values: [N] or [N, d] interpolated samples.
      segment: [N] int, the index of the fall-free stretch each sample is in.
    """

    times: np.ndarray
    values: np.ndarray
    segment: np.ndarray


@dataclasses.dataclass(frozen=True)
class FixedPoint:
    """Least-squares fit of the return map ``x_{n+1} = offset + slope x_n``.

    Attributes:
      point: the fixed point x* (nan if the slope is 1 or undetermined).
      slope: ds/dx of the map at x* (nan if the samples have no spread).
      offset: the intercept c.
      stable: ``|slope| < 1``.
      n_pairs: pairs used in the final fit.
      rms_residual: root mean square residual of that fit.
    """

    point: float
    slope: float
    offset: float
    stable: bool
    n_pairs: int
    rms_residual: float


def _as_1d(name: str, a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 1:
        raise ConfigError(f"{name} must be 1-D, got shape {a.shape}")
    return a


def poincare_section(
    signal, phase, dt: float, valid=None, t0: float = 0.0
) -> PoincareSection:
    """Sample ``signal`` where ``phase`` crosses zero upwards.

    Args:
      signal: [T] or [T, d] the sampled quantity (e.g. tilt, rad).
      phase: [T] the phase signal (e.g. left hip pitch command).
      dt: sample period in s.
      valid: optional [T] bool; crossings touching an invalid sample are
        dropped, and each invalid stretch (a fall, a reset) starts a new
        segment.
      t0: time of sample 0.
    """
    signal = np.asarray(signal, dtype=float)
    phase = _as_1d("phase", phase)
    n = phase.shape[0]
    if signal.shape[0] != n:
        raise ConfigError(f"signal has {signal.shape[0]} samples but phase has {n}")
    if not dt > 0:
        raise ConfigError(f"dt must be > 0, got {dt}")
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != (n,):
        raise ConfigError(f"valid must have shape ({n},), got {valid.shape}")
    i = np.nonzero((phase[:-1] < 0.0) & (phase[1:] >= 0.0))[0]
    i = i[valid[i] & valid[i + 1]]
    frac = -phase[i] / (phase[i + 1] - phase[i])
    shape = (-1,) + (1,) * (signal.ndim - 1)
    values = signal[i] + frac.reshape(shape) * (signal[i + 1] - signal[i])
    times = t0 + (i + frac) * dt
    # Segment id = number of invalid samples seen before the crossing.
    segment_at = np.cumsum(~valid)
    return PoincareSection(times=times, values=values, segment=segment_at[i])


def return_map(section: PoincareSection | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(x_n, x_{n+1})`` of consecutive samples within one segment.

    Accepts a :class:`PoincareSection` or a plain [N] (or [N, d]) array of
    samples (one segment).
    """
    if isinstance(section, PoincareSection):
        x, seg = np.asarray(section.values, float), section.segment
    else:
        x = np.asarray(section, float)
        seg = np.zeros(x.shape[0], int)
    same = seg[1:] == seg[:-1]
    return x[:-1][same], x[1:][same]


def _lstsq(x, y):
    design = np.stack([np.ones_like(x), x], axis=1)
    (offset, slope), *_ = np.linalg.lstsq(design, y, rcond=None)
    resid = y - (offset + slope * x)
    return float(offset), float(slope), float(np.sqrt(np.mean(resid**2)))


def fit_fixed_point(
    x_n, x_next, near_fraction: float = 0.5, min_pairs: int = 4
) -> FixedPoint:
    """Fixed point and slope of a 1-D return map by least squares.

    Args:
      x_n, x_next: [N] the pairs of :func:`return_map` (one tilt axis).
      near_fraction: the second fit keeps this fraction of the pairs, those
        with ``x_n`` nearest the first fit's fixed point (at least
        ``min_pairs``); 1.0 fits once on all pairs.
      min_pairs: fewer pairs than this raise :class:`ConfigError`.
    """
    x_n, x_next = _as_1d("x_n", x_n), _as_1d("x_next", x_next)
    if x_n.shape != x_next.shape:
        raise ConfigError("x_n and x_next must have the same length")
    if not 0.0 < near_fraction <= 1.0:
        raise ConfigError(f"near_fraction must be in (0, 1], got {near_fraction}")
    if x_n.shape[0] < min_pairs:
        raise ConfigError(
            f"need at least {min_pairs} return-map pairs, got {x_n.shape[0]}"
        )
    if np.ptp(x_n) <= 1e-12 * max(1.0, float(np.abs(x_n).max())):
        # No spread: every cycle gives the same sample; the slope is undefined.
        point = float(np.mean(x_next))
        return FixedPoint(point, float("nan"), float("nan"), False, x_n.shape[0], 0.0)

    def point_of(offset, slope):
        return offset / (1.0 - slope) if slope != 1.0 else float("nan")

    offset, slope, rms = _lstsq(x_n, x_next)
    n_used = x_n.shape[0]
    point = point_of(offset, slope)
    if near_fraction < 1.0 and np.isfinite(point):
        k = max(min_pairs, int(np.ceil(near_fraction * x_n.shape[0])))
        near = np.argsort(np.abs(x_n - point))[:k]
        if np.ptp(x_n[near]) > 0:
            offset, slope, rms = _lstsq(x_n[near], x_next[near])
            n_used = k
            point = point_of(offset, slope)
    return FixedPoint(
        point=float(point),
        slope=slope,
        offset=offset,
        stable=bool(abs(slope) < 1.0),
        n_pairs=int(n_used),
        rms_residual=rms,
    )


def cobweb(samples) -> np.ndarray:
    """The cobweb staircase of a sample sequence, [2N - 1, 2] points.

    ``(x_0, x_0), (x_0, x_1), (x_1, x_1), (x_1, x_2), ...``: vertical moves
    to the map, horizontal moves to the diagonal.
    """
    x = _as_1d("samples", samples)
    if x.shape[0] < 1:
        return np.zeros((0, 2))
    pts = [(x[0], x[0])]
    for a, b in zip(x[:-1], x[1:], strict=True):
        pts.append((a, b))
        pts.append((b, b))
    return np.asarray(pts, float)


def fall_times(falls, dt: float, t0: float = 0.0) -> np.ndarray:
    """Times (s) of the control cycles flagged as falls, [F]."""
    falls = _as_1d("falls", np.asarray(falls, float)).astype(bool)
    return t0 + np.nonzero(falls)[0] * dt


def learning_time(falls, dt: float, t0: float = 0.0) -> float:
    """The paper's learning time: the time of the last fall in s (0 if none)."""
    times = fall_times(falls, dt, t0)
    return float(times[-1]) if times.size else 0.0


def steady_tilt(tilt, dt: float, window_s: float, falls=None) -> dict:
    """Tilt statistics over the last ``window_s`` seconds of a run.

    Args:
      tilt: [T] or [T, d] tilt in rad.
      dt: sample period in s.
      window_s: length of the final window in s (clipped to the run).
      falls: optional [T] bool fall flags, to report falls inside the window.

    Returns:
      dict with ``mean`` and ``mean_abs`` (floats or [d] arrays, rad),
      ``window_s`` (the window actually used) and ``falls_in_window``.
    """
    tilt = np.asarray(tilt, float)
    if not window_s > 0:
        raise ConfigError(f"window_s must be > 0, got {window_s}")
    n = min(tilt.shape[0], max(1, int(round(window_s / dt))))
    last = tilt[-n:]
    falls_in = 0 if falls is None else int(np.sum(np.asarray(falls, bool)[-n:]))
    return {
        "mean": last.mean(axis=0),
        "mean_abs": np.abs(last).mean(axis=0),
        "window_s": n * dt,
        "falls_in_window": falls_in,
    }
