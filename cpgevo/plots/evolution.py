"""Figures of an evolution run: Fig. 7 (the interconnection structure), Fig. 8
(fitness over generations) and a sweep's trade-off plot.

Each function takes arrays (or metrics rows) and a path, draws with matplotlib's
Agg backend, and returns the path.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cpgevo.plots import save_figure

# Neuron positions for Fig. 7: the left leg's six neurons on the left, the
# right leg's on the right; hip pitch, hip roll, knee pairs from top to bottom.
_LEFT = (0, 1, 2, 3, 8, 9)
_RIGHT = (4, 5, 6, 7, 10, 11)


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _positions() -> np.ndarray:
    pos = np.zeros((12, 2))
    for row, (a, b) in enumerate(zip(_LEFT, _RIGHT, strict=True)):
        pos[a] = (-1.0 - 0.4 * (row % 2), -row)
        pos[b] = (1.0 + 0.4 * (row % 2), -row)
    return pos


def plot_structure(W: np.ndarray, path, title: str = "", importance=None) -> Path:
    """Fig. 7: the 12 neurons and their connections, edge width by weight.

    Args:
        W: float[12, 12] decoded weights, ``W[i, j]`` from source j to
            destination i (``genome.decode``); zeros are drawn as no edge.
        path: output image path.
        importance: optional float[12, 12] in W's layout: edge width by it
            instead (``cpgevo.analysis.connections``); edges of importance <= 0 dotted.
    """
    plt = _plt()
    W = np.asarray(W, float)
    pos = _positions()
    width = W if importance is None else np.clip(np.asarray(importance, float), 0, None)
    wmax = max(float(width.max()), 1e-9)
    fig, ax = plt.subplots(figsize=(6, 7))
    for i in range(12):
        for j in range(12):
            if W[i, j] <= 0 or i == j:
                continue
            w = width[i, j]
            (x0, y0), (x1, y1) = pos[j], pos[i]
            ax.annotate(
                "",
                xy=(x1, y1),
                xytext=(x0, y0),
                arrowprops=dict(
                    arrowstyle="-|>",
                    lw=0.3 + 3.0 * w / wmax,
                    alpha=0.35 + 0.5 * w / wmax,
                    color="tab:blue" if (j in _LEFT) else "tab:red",
                    connectionstyle="arc3,rad=0.15",
                    linestyle=":" if w <= 0 else "-",
                    shrinkA=9,
                    shrinkB=9,
                ),
            )
    for n, (x, y) in enumerate(pos):
        ax.scatter([x], [y], s=420, c="white", edgecolors="black", zorder=3)
        ax.text(x, y, str(n + 1), ha="center", va="center", zorder=4)
    joints = ("hip pitch", "", "hip roll", "", "knee", "")
    for row, name in enumerate(joints):
        if name:
            ax.text(0, -row - 0.5, name, ha="center", va="center", fontsize=8)
    ax.text(-1.2, 0.8, "left leg", ha="center")
    ax.text(1.2, 0.8, "right leg", ha="center")
    n_edges = int(((W > 0) & ~np.eye(12, dtype=bool)).sum())
    ax.set_title(title or f"interconnection structure ({n_edges} connections)")
    ax.set_xlim(-2.0, 2.0)
    ax.set_ylim(-6.0, 1.3)
    ax.axis("off")
    return save_figure(fig, path, tight=True)


def plot_fitness(rows: Sequence[dict], path, title: str = "") -> Path:
    """Fig. 8: best and mean fitness over generations (rows of metrics.jsonl)."""
    plt = _plt()
    gen = np.array([r["generation"] for r in rows], float)
    best = np.array([r["best"] for r in rows], float)
    mean = np.array([r["mean"] for r in rows], float)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(gen, best, label="best")
    ax.plot(gen, mean, label="population mean", alpha=0.7)
    finite = np.concatenate([best, mean])
    finite = finite[np.isfinite(finite)]
    if finite.size and finite.min() > 0 and finite.max() / finite.min() > 50:
        ax.set_yscale("log")
    ax.set_xlabel("generation")
    ax.set_ylabel("fitness (lower is better)")
    ax.set_title(title or "fitness over generations")
    ax.legend()
    ax.grid(alpha=0.3)
    return save_figure(fig, path, tight=True)


def plot_fitness_3d(rows: Sequence[dict], path, desired_speed: float = 0.1) -> Path:
    """Fig. 8 of a 3-D run: best and mean fitness, and the best genome's
    survival (mean time to the first fall, fraction of starts that stay up)
    and forward speed per generation (rows of metrics.jsonl)."""
    plt = _plt()
    gen = np.array([r["generation"] for r in rows], float)

    def term(name):
        return np.array([r["terms"][name] for r in rows], float)

    fig, axes = plt.subplots(3, 1, figsize=(6, 7), sharex=True)
    axes[0].plot(gen, [r["best"] for r in rows], label="best")
    axes[0].plot(gen, [r["mean"] for r in rows], label="population mean", alpha=0.7)
    axes[0].set_ylabel("3-D fitness (lower is better)")
    axes[0].legend()
    axes[1].plot(gen, term("survival_s"), label="mean time to first fall (s)")
    ax2 = axes[1].twinx()
    ax2.plot(gen, term("upright_fraction"), color="tab:green", alpha=0.7)
    ax2.set_ylabel("starts that stay up", color="tab:green")
    ax2.set_ylim(-0.05, 1.05)
    axes[1].set_ylabel("survival (s)")
    axes[2].plot(gen, term("forward_speed"), label="best genome")
    axes[2].axhline(desired_speed, color="0.5", ls="--", label="d_v")
    axes[2].set_ylabel("forward speed (m/s)")
    axes[2].set_xlabel("generation")
    axes[2].legend()
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title("3-D evolution: fitness, survival and speed of the best")
    return save_figure(fig, path, tight=True)


def plot_tradeoff(
    names: Sequence[str], terms: np.ndarray, term_names: Sequence[str], path
) -> Path:
    """Each sweep run's best genome in terms of the five fitness terms.

    Args:
        names: S run names.
        terms: float[S, 6] the terms of each run's best genome.
        term_names: the 5 term names.
    """
    plt = _plt()
    terms = np.asarray(terms, float)
    s, t = terms.shape
    fig, axes = plt.subplots(1, t, figsize=(2.4 * t, 3.2), sharey=True)
    axes = np.atleast_1d(axes)
    y = np.arange(s)
    for k, ax in enumerate(axes):
        ax.barh(y, terms[:, k], color=plt.cm.tab10(k % 10))
        ax.set_title(term_names[k], fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, list(names))
    fig.suptitle("sweep trade-off: terms of each run's best genome")
    return save_figure(fig, path, tight=True)
