"""Figures. Each function takes arrays and a path and writes one PNG.

``gait`` holds the oscillator and walking figures (Fig. 6), ``evolution`` the
run figures (Figs. 7, 8, sweeps), ``balance`` the 3-D ones (Figs. 10, 11),
``connections`` the connection analysis (Fig. 7 by importance, a heat map).
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402

from cpgevo.errors import CpgevoError  # noqa: E402


def save_figure(fig, path, tight: bool = False) -> Path:
    """Write ``fig`` to ``path`` (parents created) and close it.

    An unwritable path raises ``CpgevoError`` naming it.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if tight:
            fig.tight_layout()
        fig.savefig(path, dpi=110)
    except OSError as err:
        raise CpgevoError(f"cannot write figure {path}: {err.strerror}") from None
    finally:
        plt.close(fig)
    return path
