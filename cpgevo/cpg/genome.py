"""The 53-gene chromosome: Table I's interconnection map and Eq. (7).

Genes 1..50 are connection weights, genes 51..53 joint gains (which joint
each scales is the joint reading's: ``gait.Reading.gain_names``). A weight gene
``<= 0`` means "no connection" (Eq. 7; docs/decisions.md, reading note 2). In
code the genes are indexed 0..52.

``TABLE_I`` is the corrected Table I (docs/decisions.md, "Reading notes"),
printed orientation: rows are
the source neuron j, columns the destination neuron i, entries the gene number
(0 = always unconnected). ``decode`` returns ``W`` with destination rows, the
transpose of the printed table, so that ``W @ y`` is the input sum of Eq. (1).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.errors import ConfigError, InputFileError, MissingPathError

N_GENES = 53
N_WEIGHT_GENES = 50
N_GAINS = 3

# fmt: off
TABLE_I = np.array([
    # dst: 1   2   3   4   5   6   7   8   9  10  11  12
    [0,  1,  2,  3,  4,  5,  6,  7, 29, 37, 33, 41],   # src 1
    [8,  0,  9, 10, 11, 12, 13, 14, 30, 38, 34, 42],   # src 2
    [15, 16,  0, 17, 18, 19, 20, 21, 31, 39, 35, 43],  # src 3
    [22, 23, 24,  0, 25, 26, 27, 28, 32, 40, 36, 44],  # src 4
    [4,  5,  6,  7,  0,  1,  2,  3, 33, 41, 29, 37],   # src 5
    [11, 12, 13, 14,  8,  0,  9, 10, 34, 42, 30, 38],  # src 6
    [18, 19, 20, 21, 15, 16,  0, 17, 35, 43, 31, 39],  # src 7
    [25, 26, 27, 28, 22, 23, 24,  0, 36, 44, 32, 40],  # src 8
    [0,  0,  0,  0,  0,  0,  0,  0,  0, 48, 46, 49],   # src 9
    [0,  0,  0,  0,  0,  0,  0,  0, 45,  0, 47, 50],   # src 10
    [0,  0,  0,  0,  0,  0,  0,  0, 46, 49,  0, 48],   # src 11
    [0,  0,  0,  0,  0,  0,  0,  0, 47, 50, 45,  0],   # src 12
], dtype=np.int32)

# The corrected Table IV (docs/decisions.md, "Reading notes"), oriented as TABLE_I.
TABLE_IV = np.array([
    [0, 0, 0, 0, 2.09, 0, 3.07, 0.87, 0, 1.23, 1.02, 1.09],
    [0, 0, 3.45, 0, 1.96, 0, 3.50, 2.21, 0.92, 2.92, 0, 0],
    [1.65, 0, 0, 1.58, 0.67, 0.43, 1.50, 0.23, 2.92, 1.97, 0.38, 2.77],
    [0, 0, 0, 0, 1.39, 0, 0, 0.51, 3.32, 0, 2.02, 3.50],
    [2.09, 0, 3.07, 0.87, 0, 0, 0, 0, 1.02, 1.09, 0, 1.23],
    [1.96, 0, 3.50, 2.21, 0, 0, 3.45, 0, 0, 0, 0.92, 2.92],
    [0.67, 0.43, 1.50, 0.23, 1.65, 0, 0, 1.58, 0.38, 2.77, 2.92, 1.97],
    [1.39, 0, 0, 0.51, 0, 0, 0, 0, 2.02, 3.50, 3.32, 0],
    [0, 0, 0, 0, 0, 0, 0, 0, 0, 0.80, 2.89, 1.97],
    [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2.81, 0],
    [0, 0, 0, 0, 0, 0, 0, 0, 2.89, 1.97, 0, 0.80],
    [0, 0, 0, 0, 0, 0, 0, 0, 2.81, 0, 0, 0],
], dtype=np.float32)
# fmt: on

PAPER_GAINS = (1.069, 1.389, 2.830)  # mu_0, mu_1, mu_2 (Section V.B)

# Gene index (0-based) of each W[i, j] (destination i, source j), -1 = fixed 0.
_W_GENE = TABLE_I.T - 1
_W_CONNECTABLE = _W_GENE >= 0
_W_GENE_SAFE = np.where(_W_CONNECTABLE, _W_GENE, 0)

# Swapping the legs relabels neurons 1-4 <-> 5-8, 9 <-> 11, 10 <-> 12.
LEG_SWAP = np.array([4, 5, 6, 7, 0, 1, 2, 3, 10, 11, 8, 9])


@dataclasses.dataclass(frozen=True)
class GenomeBounds:
    """Gene bounds (Table III): weights in [-3.5, 3.5], gains in [0.8, 3.0]."""

    weight_min: float = -3.5
    weight_max: float = 3.5
    gain_min: float = 0.8
    gain_max: float = 3.0

    def __post_init__(self):
        for name in ("weight_min", "weight_max", "gain_min", "gain_max"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not np.isfinite(value):
                raise ConfigError(
                    f"bounds.{name} must be a finite number, got {value!r}"
                )
        if not self.weight_min < self.weight_max:
            raise ConfigError(
                f"bounds.weight_min ({self.weight_min}) must be below "
                f"bounds.weight_max ({self.weight_max})"
            )
        if not self.gain_min < self.gain_max:
            raise ConfigError(
                f"bounds.gain_min ({self.gain_min}) must be below "
                f"bounds.gain_max ({self.gain_max})"
            )

    def low(self) -> np.ndarray:
        return np.concatenate(
            [np.full(N_WEIGHT_GENES, self.weight_min), np.full(N_GAINS, self.gain_min)]
        ).astype(np.float32)

    def high(self) -> np.ndarray:
        return np.concatenate(
            [np.full(N_WEIGHT_GENES, self.weight_max), np.full(N_GAINS, self.gain_max)]
        ).astype(np.float32)


def _check_genes(genes) -> None:
    if jnp.shape(genes)[-1:] != (N_GENES,):
        raise ConfigError(f"genes must have shape [..., 53], got {jnp.shape(genes)}")


def sample(key: jax.Array, n: int, bounds: GenomeBounds | None = None) -> jax.Array:
    """``n`` genomes uniform in the bounds, ``[n, 53]`` float32."""
    bounds = GenomeBounds() if bounds is None else bounds
    return sample_in(key, n, bounds.low(), bounds.high())


def sample_in(key: jax.Array, n: int, low, high) -> jax.Array:
    """``n`` genomes uniform in ``[low[G], high[G]]``, ``[n, G]`` float32 (a
    genome with evolved feedback gains has G > 53: ``RunConfig.gene_bounds``)."""
    if not isinstance(n, int | np.integer) or n < 1:
        raise ConfigError(f"n must be a positive integer, got {n!r}")
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    return jax.random.uniform(
        key, (n, low.shape[0]), jnp.float32, minval=low, maxval=high
    )


def clip(genes: jax.Array, bounds: GenomeBounds | None = None) -> jax.Array:
    """Clip genes to the bounds (NaN stays NaN, so it can be detected)."""
    bounds = GenomeBounds() if bounds is None else bounds
    _check_genes(genes)
    genes = jnp.asarray(genes)
    low = jnp.broadcast_to(bounds.low(), genes.shape)
    high = jnp.broadcast_to(bounds.high(), genes.shape)
    return jnp.clip(genes, low, high)


def decode(genes: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eq. (7) and Table I: genes to weights and gains.

    Args:
      genes: ``[..., 53]``, any leading batch shape.

    Returns:
      ``W[..., 12, 12]`` (destination rows, source columns; a gene ``<= 0``
      gives 0) and ``mu[..., 3]`` (hip pitch, hip roll, knee gains).
    """
    genes = jnp.asarray(genes)
    _check_genes(genes)
    weights = genes[..., :N_WEIGHT_GENES]
    weights = jnp.where(weights > 0, weights, 0.0)
    W = jnp.where(_W_CONNECTABLE, weights[..., _W_GENE_SAFE], 0.0)
    return W, genes[..., N_WEIGHT_GENES:]


def paper_genome() -> np.ndarray:
    """The corrected Table IV solution as 53 genes (unlisted weights -1)."""
    genes = np.full(N_GENES, -1.0, np.float32)
    src, dst = np.nonzero(TABLE_IV)
    genes[TABLE_I[src, dst] - 1] = TABLE_IV[src, dst]
    genes[N_WEIGHT_GENES:] = PAPER_GAINS
    return genes


def paper_weights() -> np.ndarray:
    """The corrected Table IV as ``W[12, 12]`` with destination rows."""
    return TABLE_IV.T.copy()


def load_genes(path) -> np.ndarray:
    """Read a genes file: a JSON list of 53 finite numbers, or an object with
    a ``"genes"`` list (the ``best.json`` that ``cpgevo evolve`` writes; of a
    run with evolved feedback gains, its 53 gait genes: :func:`load_gait`).

    Raises ``MissingPathError`` or ``InputFileError`` naming the file.
    """
    return load_gait(path)[0]


def load_gait(path) -> tuple[np.ndarray, str | None]:
    """``(genes[53], feedback)``: a genes file's gait and, for the
    ``best.json`` of a run with sensory feedback, the feedback spec with its
    evolved gains set (``cpgevo.body.feedback``; None otherwise). Such a file has
    ``53 + feedback_genes (+ command_genes)`` genes; a steering run's command
    gains are not returned (its gait at the neutral command, ``cpgevo.cpg.command``)."""
    p = Path(path)
    if not p.is_file():
        raise MissingPathError(f"genes file not found: {path}")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputFileError(f"{path}: not valid JSON ({err})") from None
    spec, extra = None, 0
    if isinstance(data, dict):
        if "genes" not in data:
            raise InputFileError(f"{path}: a JSON object needs a 'genes' key")
        spec = data.get("feedback")
        if spec is not None and not isinstance(spec, str):
            raise InputFileError(f"{path}: 'feedback' must be a string")
        for key in ("feedback_genes", "command_genes"):
            n = data.get(key, 0)
            if not (isinstance(n, int) and not isinstance(n, bool) and n >= 0):
                raise InputFileError(f"{path}: '{key}' must be an integer >= 0")
            extra += n
        data = data["genes"]
    if not isinstance(data, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in data
    ):
        raise InputFileError(f"{path}: genes must be a JSON list of numbers")
    if len(data) != N_GENES + extra:
        raise InputFileError(
            f"{path}: expected {N_GENES + extra} genes, got {len(data)}"
        )
    genes = np.asarray(data, np.float32)
    if not np.all(np.isfinite(genes)):
        raise InputFileError(f"{path}: genes must be finite numbers")
    return genes[:N_GENES], spec
