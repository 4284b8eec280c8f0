"""Oscillator and gait figures: neuron outputs, joint angles, Fig. 6."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from cpgevo.plots import save_figure

JOINT_LABELS = (
    "left hip pitch", "left hip roll", "right hip pitch",
    "right hip roll", "left knee", "right knee",
)  # fmt: skip


def plot_oscillator(y, theta, dt, path) -> Path:
    """The 12 neuron outputs and the 6 oscillator joint angles over time.

    Args:
      y: outputs ``[T, 12]``.
      theta: joint angles of Eq. (4) ``[T, 6]`` (rad).
      dt: sample period (s).
      path: PNG path.
    """
    y, theta = np.asarray(y), np.asarray(theta)
    t = np.arange(len(y)) * dt
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    for i in range(12):
        ax = axes[0] if i < 8 else axes[1]
        ax.plot(t, y[:, i], lw=1, label=f"y{i + 1}")
    axes[0].set_ylabel("hip neurons 1-8")
    axes[1].set_ylabel("knee neurons 9-12")
    for ax in axes[:2]:
        ax.legend(ncol=8, fontsize=7, loc="upper right")
    for n in range(6):
        style = "-" if "left" in JOINT_LABELS[n] else "--"
        axes[2].plot(t, theta[:, n], style, lw=1.2, label=JOINT_LABELS[n])
    axes[2].set_ylabel("joint angle theta (rad)")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(ncol=3, fontsize=7, loc="upper right")
    fig.suptitle("Matsuoka oscillator: outputs (Eq. 3) and joint angles (Eq. 4)")
    fig.tight_layout()
    return save_figure(fig, path)


def _stick_lines(joints, sole, trunk, axis):
    """Polylines of both legs in one plane: trunk -> 6 joints -> sole."""
    lines = []
    for side in range(2):
        pts = np.concatenate([trunk[None], joints[side], sole[side][None]], axis=0)
        lines.append(pts[:, axis])
    return lines


def plot_fig6(trace, path, title="walking pattern", every=8, dt=0.01) -> Path:
    """Fig. 6: stick figures of a walk (sagittal and frontal) and its curves.

    Args:
      trace: a ``cpgevo.planar.walker2d.WalkTrace`` (one genome, arrays ``[T, ...]``).
      path: PNG path.
      title: figure title.
      every: draw a stick figure every ``every`` control steps.
    """
    obs = trace.obs
    joints, sole = np.asarray(trace.joints), np.asarray(trace.sole)
    trunk = np.asarray(obs.trunk)
    t = np.arange(len(trunk)) * dt
    fig = plt.figure(figsize=(12, 9))
    grid = fig.add_gridspec(3, 3)
    ax_sag = fig.add_subplot(grid[0, :])
    ax_front = fig.add_subplot(grid[1, 0])
    ax_q = fig.add_subplot(grid[1, 1:])
    ax_v = fig.add_subplot(grid[2, :2])
    ax_com = fig.add_subplot(grid[2, 2])
    colors = ("tab:blue", "tab:red")  # left, right
    for k in range(0, len(trunk), every):
        for side, line in enumerate(_stick_lines(joints[k], sole[k], trunk[k], [0, 2])):
            ax_sag.plot(line[:, 0], line[:, 1], color=colors[side], lw=0.6, alpha=0.6)
        for side, line in enumerate(_stick_lines(joints[k], sole[k], trunk[k], [1, 2])):
            ax_front.plot(line[:, 0], line[:, 1], color=colors[side], lw=0.4, alpha=0.3)
    ax_sag.plot(trunk[:, 0], trunk[:, 2], "k-", lw=1, label="trunk")
    if getattr(trace, "zmp", None) is not None:
        zmp_x = np.asarray(trace.zmp)[:, 0]
        ax_sag.plot(zmp_x, np.zeros_like(zmp_x), "m.", ms=1.5, label="ZMP")
    ax_sag.plot(
        np.asarray(obs.com)[:, 0], np.asarray(obs.com)[:, 2], "g--", lw=1, label="CoM"
    )
    ax_sag.axhline(0.0, color="0.5", lw=0.8)
    ax_sag.set_aspect("equal")
    ax_sag.set_xlabel("x forward (m)")
    ax_sag.set_ylabel("z (m)")
    ax_sag.legend(loc="upper left", fontsize=8)
    ax_sag.set_title("sagittal plane (left blue, right red)")
    ax_front.axhline(0.0, color="0.5", lw=0.8)
    ax_front.set_aspect("equal")
    ax_front.set_xlabel("y left (m)")
    ax_front.set_title("frontal plane")
    q = np.asarray(trace.q)
    for idx, name in ((2, "L hip pitch"), (8, "R hip pitch"), (1, "L hip roll"),
                      (7, "R hip roll"), (3, "L knee"), (9, "R knee")):  # fmt: skip
        ax_q.plot(t, q[:, idx], lw=1, label=name)
    ax_q.set_ylabel("joint target (rad)")
    ax_q.legend(ncol=3, fontsize=7)
    speed = np.asarray(obs.speed)
    ax_v.plot(t, speed, lw=0.6, color="0.6", label="step-to-step")
    window = max(int(0.25 / dt), 1)
    ax_v.plot(t, np.convolve(speed, np.ones(window) / window, "same"), lw=1.2,
              label="0.25 s mean")  # fmt: skip
    switched = np.asarray(obs.switched)
    ax_v.plot(t[switched], np.zeros(switched.sum()), "k|", ms=10, label="touch-down")
    ax_v.set_xlabel("time (s)")
    ax_v.set_ylabel("trunk speed (m/s)")
    ax_v.legend(fontsize=7)
    com, anchor = np.asarray(obs.com), np.asarray(obs.anchor)
    ax_com.plot(t, com[:, 0] - anchor[:, 0], label="forward")
    ax_com.plot(t, com[:, 1] - anchor[:, 1], label="lateral")
    zmp_out = getattr(trace, "zmp_outside", None)
    if zmp_out is not None:
        ax_com.plot(t, np.asarray(zmp_out), "k-", lw=0.9, label="ZMP outside support")
    ax_com.set_xlabel("time (s)")
    ax_com.set_ylabel("CoM - support foot, ZMP (m)")
    ax_com.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)
