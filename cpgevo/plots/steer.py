"""The steering figure (``cpgevo steer``, beyond the paper): a robot's path in
the start's frame (waypoints marked), and its commanded against measured
forward speed and yaw rate over the walk. Arrays in, PNG out: the measuring
is ``cpgevo.analysis.steer_run``'s."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from cpgevo.plots import save_figure


def plot_steer(
    xy,
    waypoints,
    reach,
    t,
    cmd,
    t_meas,
    speed,
    turn,
    fell_s,
    title,
    path,
    window_s: float = 1.0,
    sent=None,
) -> Path:
    """``steer.png``.

    Args:
      xy: ``[P, 2]`` the CoM's path (m, x ahead, y left of the start).
      waypoints: ``[W, 2]`` (m; may be empty); ``reach``: their radius (m).
      t, cmd: ``[T]`` s and ``[T, 2]`` the commanded speed and yaw rate.
      t_meas, speed, turn: ``[M]`` the measured speed (m/s) and yaw rate
        (rad/s) over a ``window_s`` sliding window, at its centre.
      fell_s: the first fall (s) or None.
      title, path: the figure's title and PNG path.
      sent: ``[T, 2]`` what the steering loops sent to the gait, or None.
    """
    fig = plt.figure(figsize=(11, 4.2))
    ax0 = fig.add_subplot(1, 3, 1)
    xy = np.asarray(xy, float).reshape(-1, 2)
    ax0.plot(xy[:, 0], xy[:, 1], lw=1.2, label="CoM")
    pts = np.asarray(waypoints, float).reshape(-1, 2)
    if len(pts):
        ax0.plot(*np.vstack([[0, 0], pts]).T, "k--", lw=0.8, label="waypoints")
        for p in pts:
            ax0.add_patch(plt.Circle(p, reach, fill=False, color="k", lw=0.6))
    ax0.plot(0, 0, "go", ms=5, label="start")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.set_xlabel("x ahead (m)")
    ax0.set_ylabel("y left (m)")
    ax0.legend(fontsize=7)
    ax0.set_title("path")
    for k, name in enumerate(("forward speed (m/s)", "yaw rate (rad/s)")):
        ax = fig.add_subplot(1, 3, 2 + k)
        ax.plot(t, np.asarray(cmd)[:, k], "k", lw=1.0, label="commanded")
        if sent is not None:
            ax.plot(t, np.asarray(sent)[:, k], color="0.6", lw=0.6, label="sent")
        meas = speed if k == 0 else turn
        if len(t_meas):
            ax.plot(t_meas, meas, lw=1.0, label=f"measured ({window_s:g} s window)")
        if fell_s is not None:
            ax.axvline(fell_s, color="r", ls=":", lw=0.8, label="fall")
        ax.set_xlabel("t (s)")
        ax.set_title(name)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)
