"""The figure of ``cpgevo check`` (``check.png``): survival against push
impulse, one line per direction, and survival per perturbed start, model
variation and slope (``cpgevo.body.check``'s dict in, PNG out)."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt

from cpgevo.plots import save_figure


def plot_check(c: dict, path, title: str | None = None) -> Path:
    """Two panels: a) survival (%) against push impulse (N*s) per direction;
    b) survival (%) of each other group of the check."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    pushes = c["pushes"]
    for name in ("left", "right", "front", "back"):
        rows = pushes.get(name, [])
        a.plot([r["impulse_Ns"] for r in rows], [100 * r["survival"] for r in rows],
               "o-", label=name)  # fmt: skip
    a.set_xlabel(f"push impulse (N*s, over {pushes['duration_s']:g} s)")
    a.set_ylabel("walks that stay up (%)")
    a.set_ylim(-5, 105)
    a.set_title("a) pushes on the trunk")
    a.legend()
    names, values = [], []
    for s in c["starts"]:
        names.append(f"start {s['joint_noise_rad']:g} rad")
        values.append(100 * s["survival"])
    for s in c["variations"]:
        names.append(s["name"])
        values.append(100 * s["survival"])
    for s in c["slopes"]:
        names.append(f"slope {s['slope_deg']:+g} deg")
        values.append(100 * s["survival"])
    y = range(len(names))
    b.barh(y, values, color="tab:blue")
    b.set_yticks(list(y), names)
    b.invert_yaxis()
    b.set_xlim(0, 100)
    b.set_xlabel("walks that stay up (%)")
    b.set_title(f"b) starts, model, slope ({c['seconds']:g} s walks)")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, tight=True)
