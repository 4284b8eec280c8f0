"""The 3-D balance figures: Fig. 10 (learning signals), Fig. 11a/b (stability).

Fig. 10: a) body angular velocity (pitch, roll), b) body tilt (pitch, roll)
over time, falls marked. Fig. 11a: the tilt's phase portrait (tilt, tilt rate)
with its Poincare section, and the return map with its least-squares line and
fixed point. Fig. 11b: the cobweb diagram of the return map.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from cpgevo.measure.stability import FixedPoint, cobweb
from cpgevo.plots import save_figure


def _mark_falls(ax, fall_times, label=True):
    for i, tf in enumerate(np.asarray(fall_times, float).ravel()):
        ax.axvline(
            tf, color="k", ls=":", lw=0.8, label="fall" if label and i == 0 else None
        )


def plot_learning_signals(
    t, gyro, tilt, path, fall_times=(), learning_time=None, title=None
) -> Path:
    """Fig. 10: angular velocity and tilt of the body over time.

    Args:
      t: [T] time in s.
      gyro: [T, 2] body angular velocity (pitch, roll) in rad/s.
      tilt: [T, 2] body tilt (pitch, roll) in rad.
      path: PNG path.
      fall_times: [F] times of the falls (s), drawn as dotted lines.
      learning_time: time of the last fall (s), annotated if given.
      title: optional figure title.
    """
    t, gyro, tilt = np.asarray(t), np.asarray(gyro), np.asarray(tilt)
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for ax, data, unit, name in (
        (axes[0], gyro, "rad/s", "a) angular velocity"),
        (axes[1], tilt, "rad", "b) tilt angle"),
    ):
        ax.plot(t, data[:, 0], lw=0.8, label="pitch")
        ax.plot(t, data[:, 1], lw=0.8, label="roll")
        _mark_falls(ax, fall_times)
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    if learning_time is not None and learning_time > 0:
        axes[1].annotate(
            f"last fall {learning_time:.1f} s",
            xy=(learning_time, 0.0),
            xytext=(5, 10),
            textcoords="offset points",
            fontsize=8,
        )
    axes[1].set_xlabel("time (s)")
    fig.suptitle(title or "Fig. 10: balance learning signals")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_poincare(
    tilt, tilt_rate, section_values, x_n, x_next, fit: FixedPoint | None, path,
    section_rates=None, label="pitch tilt",
) -> Path:  # fmt: skip
    """Fig. 11a: phase portrait with the Poincare section, and the return map.

    Args:
      tilt: [T] tilt in rad (one axis).
      tilt_rate: [T] its rate in rad/s.
      section_values: [N] the tilt at the section crossings.
      x_n, x_next: [M] return-map pairs.
      fit: the least-squares fixed point, or None.
      path: PNG path.
      section_rates: [N] the tilt rate at the crossings (for the portrait).
      label: axis name.
    """
    tilt, tilt_rate = np.asarray(tilt), np.asarray(tilt_rate)
    x_n, x_next = np.asarray(x_n), np.asarray(x_next)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 5))
    ax0.plot(tilt, tilt_rate, lw=0.4, alpha=0.6)
    if section_rates is not None:
        ax0.plot(section_values, section_rates, "r.", ms=4, label="Poincare section")
        ax0.legend(fontsize=8)
    ax0.set_xlabel(f"{label} (rad)")
    ax0.set_ylabel(f"{label} rate (rad/s)")
    ax0.set_title("phase diagram")
    ax0.grid(alpha=0.3)

    ax1.plot(x_n, x_next, "b.", ms=4, label="(x_n, x_n+1)")
    lo, hi = _range(x_n, x_next)
    ax1.plot([lo, hi], [lo, hi], "k-", lw=0.8, label="x_n+1 = x_n")
    if fit is not None and np.isfinite(fit.slope):
        xs = np.array([lo, hi])
        ax1.plot(xs, fit.offset + fit.slope * xs, "g--", lw=1, label="least squares")
        if np.isfinite(fit.point):
            kind = "stable" if fit.stable else "unstable"
            text = f"fixed point {fit.point:.3f} rad, slope {fit.slope:.2f} ({kind})"
            ax1.plot([fit.point], [fit.point], "ro", ms=7, label=text)
    if x_n.size == 0:
        _no_data(ax1)
    ax1.set_xlabel("x_n (rad)")
    ax1.set_ylabel("x_n+1 (rad)")
    ax1.set_title("Poincare return map")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    fig.suptitle("Fig. 11a: tilt phase diagram and Poincare map")
    fig.tight_layout()
    return save_figure(fig, path)


def _no_data(ax):
    ax.text(
        0.5, 0.5, "no return-map pairs\n(no fall-free gait cycle)",
        ha="center", va="center", transform=ax.transAxes, color="0.4",
    )  # fmt: skip


def _range(*arrays):
    vals = np.concatenate([np.asarray(a, float).ravel() for a in arrays])
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return -1.0, 1.0
    lo, hi = float(vals.min()), float(vals.max())
    pad = 0.1 * (hi - lo) if hi > lo else 0.05
    return lo - pad, hi + pad


def plot_cobweb(samples, fit: FixedPoint | None, path, label="pitch tilt") -> Path:
    """Fig. 11b: cobweb diagram of the return map of ``samples`` [N] (rad)."""
    samples = np.asarray(samples, float)
    web = cobweb(samples)
    fig, ax = plt.subplots(figsize=(6, 6))
    lo, hi = _range(samples)
    ax.plot([lo, hi], [lo, hi], "k-", lw=0.8, label="x_n+1 = x_n")
    if len(samples) > 1:
        ax.plot(samples[:-1], samples[1:], "b.", ms=4, label="return map")
    if len(web):
        ax.plot(web[:, 0], web[:, 1], "r-", lw=0.6, alpha=0.8, label="cobweb")
    if fit is not None and np.isfinite(fit.slope):
        xs = np.array([lo, hi])
        ax.plot(xs, fit.offset + fit.slope * xs, "g--", lw=1, label="least squares")
        if np.isfinite(fit.point):
            ax.plot([fit.point], [fit.point], "go", ms=7, label=f"x* = {fit.point:.3f}")
    if len(samples) < 2:
        _no_data(ax)
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_xlabel(f"{label} x_n (rad)")
    ax.set_ylabel(f"{label} x_n+1 (rad)")
    ax.set_title("Fig. 11b: cobweb diagram")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)
