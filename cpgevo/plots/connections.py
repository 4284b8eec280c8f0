"""Figures of the connection analysis (``cpgevo.analysis.connections``):
Fig. 7 with edge width by importance, and a heat map of importance across
genomes."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from cpgevo.plots import save_figure
from cpgevo.plots.evolution import plot_structure


def plot_importance(W, importance, path, title: str = "") -> Path:
    """Fig. 7 of ``W[12, 12]`` with edge width by ``importance[12, 12]`` (the
    fitness increase on removing the edge's connection; same layout as W)."""
    return plot_structure(W, path, title=title, importance=importance)


def plot_heatmap(
    values: np.ndarray,
    present: np.ndarray,
    row_labels: Sequence[str],
    col_labels: Sequence[str],
    path,
    title: str = "relative importance of each connection",
) -> Path:
    """Heat map of ``values[R, C]`` (relative importance, fraction of |fitness|)
    for the columns present in at least one row; absent cells grey.

    Args:
      values: float[R, C]. present: bool[R, C]. row_labels: R names.
      col_labels: C names (gene numbers).
    """
    values, present = np.asarray(values, float), np.asarray(present, bool)
    cols = np.nonzero(present.any(0))[0]
    shown = np.where(present[:, cols], 100 * values[:, cols], np.nan)
    finite = np.abs(shown[np.isfinite(shown)])
    vmax = max(float(finite.max()) if finite.size else 1.0, 1e-6)
    r = len(row_labels)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.28 * len(cols) + 2.5), 1.2 + 0.4 * r))
    cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.85")
    im = ax.imshow(
        np.ma.masked_invalid(shown), cmap=cmap, vmin=-vmax, vmax=vmax, aspect="auto"
    )
    ax.set_xticks(np.arange(len(cols)), [col_labels[c] for c in cols], fontsize=7)
    ax.set_yticks(np.arange(r), [str(x)[-40:] for x in row_labels], fontsize=7)
    ax.set_xlabel("connection (weight gene, Table I); grey: absent")
    fig.colorbar(im, ax=ax, label="fitness increase on removal (% of |fitness|)")
    ax.set_title(title)
    return save_figure(fig, path, tight=True)
