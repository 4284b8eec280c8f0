"""Which connections carry a gait: ablation, greedy pruning, structure across runs.

The paper's conclusion leaves "analysing the important connections" as future
work. A *connection* here is one of Table I's 50 weight genes; each sets the
two weights of a leg-swapped pair of ``W`` (``connection_pairs``). It is
present when its gene is ``> 0`` (Eq. 7) and removed by setting that gene to 0.
Its *importance* in a genome is the increase of the fitness (Eq. 13,
minimised) when it alone is removed; its *relative importance* that increase
over ``|fitness|`` of the full network.

- ``ablate``: K genomes, each with each connection removed in turn: one jitted
  batch ``[K, 51, 53]`` (index 0 the genome itself), fitness, terms and the
  walk (forward distance, steps, oscillation period and left/right lag).
- ``prune``: greedy removal of the least important connection while the
  fitness stays within ``tolerance`` of the full network's (and, if the full
  network walks, while it still walks), one batched evaluation per round,
  K genomes pruned side by side.
- ``structure``: over the best genomes of several runs, how often each
  connection is present, how important, which every walking gait shares.

The fitness params, its config and the oscillator are arguments, so a run is
analysed with the fitness it was evolved with; ``cpgevo.analysis.connections_run``
reads them from run folders and writes the report and figures.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Sequence
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.cpg import gait, genome, oscillator
from cpgevo.errors import ConfigError
from cpgevo.planar import fitness, walker2d

N_CONNECTIONS = genome.N_WEIGHT_GENES
DT = oscillator.CONTROL_PERIOD_S
DEFAULT_TOLERANCE = 0.05
# A walk "walks" when it goes forward at least this fast over the scored window
# (a fifth of the paper's desired 0.1 m/s), takes at least MIN_STEPS steps and
# its hip pitch oscillates (a finite period; a knee-and-roll shuffle with the
# hips still also moves the kinematic walker forward).
MIN_SPEED = 0.02
MIN_STEPS = 2
LAG_NAMES = ("hip_pitch", "hip_roll", "knee")
# Left/right joint pairs of Eq. (4)'s angles (gait.oscillator_angles order).
_LAG_PAIRS = ((0, 2), (1, 3), (4, 5))


# --- connections and Table I ---------------------------------------------------


def connection_pairs() -> np.ndarray:
    """``[50, 2, 2]``: the two (source, destination) neurons, 1-based, that
    each weight gene connects (Table I)."""
    pairs = np.zeros((N_CONNECTIONS, 2, 2), np.int32)
    for g in range(N_CONNECTIONS):
        src, dst = np.nonzero(genome.TABLE_I == g + 1)
        pairs[g] = np.stack([src + 1, dst + 1], axis=-1)
    return pairs


def connection_labels() -> list[str]:
    """``"12: 2>6 6>2"``: gene number (1-based) and its two weights, src>dst."""
    return [
        f"{g + 1}: " + " ".join(f"{s}>{d}" for s, d in p)
        for g, p in enumerate(connection_pairs())
    ]


def present(genes) -> np.ndarray:
    """``bool[..., 50]``: which connections a genome has (weight gene > 0)."""
    return np.asarray(genes)[..., :N_CONNECTIONS] > 0


def remove(genes, mask):
    """Genes with the connections in ``mask`` (``bool[..., 50]``) removed.

    A present connection's gene becomes 0; an absent one is left as it is,
    so removing an absent connection returns the same genome.
    """
    genes = jnp.asarray(genes, jnp.float32)
    weights = genes[..., :N_CONNECTIONS]
    weights = jnp.where(mask & (weights > 0), 0.0, weights)
    return jnp.concatenate([weights, genes[..., N_CONNECTIONS:]], axis=-1)


def removal_batch(genes) -> jax.Array:
    """``[K, 51, 53]``: each genome (index 0), then with connection j removed
    (index 1 + j)."""
    genes = jnp.asarray(genes, jnp.float32)
    k = genes.shape[0]
    mask = jnp.concatenate(
        [jnp.zeros((1, N_CONNECTIONS), bool), jnp.eye(N_CONNECTIONS, dtype=bool)]
    )
    tiled = jnp.broadcast_to(genes[:, None, :], (k, N_CONNECTIONS + 1, genome.N_GENES))
    return remove(tiled, jnp.broadcast_to(mask[None], (k, *mask.shape)))


def to_matrix(values) -> np.ndarray:
    """Per-connection values ``[..., 50]`` as ``[..., 12, 12]`` laid out like
    ``genome.decode``'s ``W`` (destination rows); unconnectable entries 0."""
    values = np.asarray(values, np.float64)
    gene = genome.TABLE_I.T - 1
    out = values[..., np.maximum(gene, 0)]
    return np.where(gene >= 0, out, 0.0)


# --- evaluation: fitness and walk in one jitted batch ---------------------------


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """Fitness and walk of a batch of genomes (host arrays, shape ``S``).

    Attributes:
      fitness: ``[*S]`` Eq. (13), ``fitness.WORST_FITNESS`` for invalid walks.
      terms: ``[*S, len(fitness.TERM_NAMES)]``.
      distance: ``[*S]`` trunk forward travel (m) over the scored window.
      steps: ``[*S]`` steps taken in the scored window.
      period: ``[*S]`` oscillation period (s) of the left hip pitch angle
        (NaN: no steady oscillation); ``None`` when not measured.
      lags: ``[*S, 3]`` right-behind-left phase lag of hip pitch, hip roll and
        knee, fraction of a period (0.5 = anti-phase); ``None`` if not measured.
      walks: ``[*S]`` valid, forward at >= MIN_SPEED, >= MIN_STEPS steps and
        (when measured) a finite hip pitch period.
    """

    fitness: np.ndarray
    terms: np.ndarray
    distance: np.ndarray
    steps: np.ndarray
    period: np.ndarray | None
    lags: np.ndarray | None
    walks: np.ndarray

    def take(self, index) -> Evaluation:
        """The same fields indexed by ``index`` (numpy indexing)."""
        return Evaluation(
            **{
                f.name: None
                if getattr(self, f.name) is None
                else getattr(self, f.name)[index]
                for f in dataclasses.fields(self)
            }
        )


def _walk(genes, config: fitness.FitnessConfig, osc):
    """Forward distance, steps and joint angles ``theta[T, 6]`` of one walk,
    walked with the fitness config's walk settings (joint reading, feet)."""
    total = config.warmup_steps + config.n_steps
    settings = config.walk
    trace = walker2d.simulate_walk(genes, total, osc, settings=settings)
    x = trace.obs.trunk[:, 0]
    start = max(config.warmup_steps - 1, 0)
    steps = jnp.sum(trace.obs.switched[config.warmup_steps :])
    _, mu = genome.decode(genes)
    theta = jax.vmap(lambda y: gait.oscillator_angles(y, mu, settings.reading))(trace.y)
    return x[-1] - x[start], steps, theta


@partial(jax.jit, static_argnums=(2, 4))
def _evaluate_jit(genes, params, config, osc, keep_theta):
    """``genes[K, B, 53]``, ``params`` batched ``[K]``: one flat vmapped batch."""

    def one(batch, p):
        result = fitness.evaluate(batch, p, config, osc)
        distance, steps, theta = jax.vmap(lambda g: _walk(g, config, osc))(batch)
        return result.fitness, result.terms, distance, steps, theta

    f, terms, distance, steps, theta = jax.vmap(one)(genes, params)
    return f, terms, distance, steps, theta if keep_theta else None


def _batched_params(params: fitness.FitnessParams, k: int) -> fitness.FitnessParams:
    """``params`` with a leading axis of size k (kept if it has one already)."""
    base = fitness.default_params()
    if np.ndim(params.weights) == np.ndim(base.weights) + 1:
        if np.shape(params.weights)[0] != k:
            raise ConfigError(
                f"batched fitness params have {np.shape(params.weights)[0]} "
                f"entries for {k} genomes"
            )
        return params
    return jax.tree.map(
        lambda x: jnp.broadcast_to(jnp.asarray(x), (k, *jnp.shape(x))), params
    )


def stack_params(params: Sequence[fitness.FitnessParams]) -> fitness.FitnessParams:
    """One ``FitnessParams`` with a leading axis over ``params``."""
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *params)


def _defaults(params, config, osc):
    params = fitness.default_params() if params is None else params
    config = fitness.default_config() if config is None else config
    osc = oscillator.default_params() if osc is None else osc
    return params, config, osc


def oscillation(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Period (s) ``[*S]`` and left/right lags ``[*S, 3]`` of ``theta[*S, T, 6]``,
    as ``cpgevo simulate`` measures them (``oscillator.measure_period``,
    ``oscillator.phase_lag``; numpy, a loop over the batch)."""
    theta = np.asarray(theta)
    lead = theta.shape[:-2]
    flat = theta.reshape(-1, *theta.shape[-2:])
    period = np.full(len(flat), np.nan)
    lags = np.full((len(flat), len(_LAG_PAIRS)), np.nan)
    with warnings.catch_warnings():  # phase_lag's median of no crossings: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        for n, th in enumerate(flat):
            period[n] = oscillator.measure_period(th[:, 0], DT, discard=0.0)
            if np.isfinite(period[n]):
                for m, (a, b) in enumerate(_LAG_PAIRS):
                    lags[n, m] = oscillator.phase_lag(
                        th[:, a], th[:, b], DT, discard=0.0
                    )
    return period.reshape(lead), lags.reshape(*lead, len(_LAG_PAIRS))


def evaluate(
    genes, params=None, config=None, osc=None, *, oscillate: bool = True
) -> Evaluation:
    """Fitness and walk of ``genes[K, B, 53]`` (or ``[K, 53]``) in one call.

    ``params`` is shared, or batched with a leading axis of size K (one per
    genome row, e.g. the members of a sweep). ``oscillate`` measures period
    and lags on the host (the scored window of Eq. (4)'s angles).
    """
    params, config, osc = _defaults(params, config, osc)
    genes = jnp.asarray(genes, jnp.float32)
    if genes.ndim not in (2, 3) or genes.shape[-1] != genome.N_GENES:
        raise ConfigError(f"genes must have shape [K, (B,) 53], got {genes.shape}")
    squeeze = genes.ndim == 2
    if squeeze:
        genes = genes[:, None, :]
    fitness.validate_params(params)
    p = _batched_params(params, genes.shape[0])
    f, terms, distance, steps, theta = _evaluate_jit(genes, p, config, osc, oscillate)
    f, distance = np.asarray(f), np.asarray(distance)
    period = lags = None
    if oscillate:
        period, lags = oscillation(np.asarray(theta)[..., config.warmup_steps :, :])
    min_distance = MIN_SPEED * config.n_steps * DT
    walks = (
        (f < fitness.WORST_FITNESS)
        & (distance >= min_distance)
        & (np.asarray(steps) >= MIN_STEPS)
    )
    if period is not None:
        walks &= np.isfinite(period)
    ev = Evaluation(
        fitness=f,
        terms=np.asarray(terms),
        distance=distance,
        steps=np.asarray(steps).astype(np.int64),
        period=period,
        lags=lags,
        walks=walks,
    )
    return ev.take((slice(None), 0)) if squeeze else ev


# --- ablation ----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Ablation:
    """Each connection of K genomes removed in turn.

    Attributes:
      genes: ``[K, 53]``.
      present: ``bool[K, 50]``.
      full: ``Evaluation`` of shape ``[K]``, the genomes as they are.
      removed: ``Evaluation`` of shape ``[K, 50]``: connection j removed
        (equal to ``full`` where j is absent).
    """

    genes: np.ndarray
    present: np.ndarray
    full: Evaluation
    removed: Evaluation

    @property
    def importance(self) -> np.ndarray:
        """``[K, 50]`` fitness increase on removal (0 for absent connections)."""
        delta = self.removed.fitness - self.full.fitness[:, None]
        return np.where(self.present, delta, 0.0)

    @property
    def relative_importance(self) -> np.ndarray:
        """``[K, 50]`` importance over ``|fitness|`` of the full genome."""
        scale = np.maximum(np.abs(self.full.fitness), 1e-12)[:, None]
        return self.importance / scale

    @property
    def delta_terms(self) -> np.ndarray:
        """``[K, 50, n_terms]`` change of each fitness term on removal."""
        delta = self.removed.terms - self.full.terms[:, None, :]
        return np.where(self.present[..., None], delta, 0.0)


def ablate(genes, params=None, config=None, osc=None) -> Ablation:
    """Remove each connection of each of ``genes[K, 53]`` in turn.

    One jitted, vmapped evaluation of ``[K, 51, 53]`` genomes (the genome and
    its 50 single removals), fitness and walk; no loop over genomes or
    connections. ``params`` shared or batched ``[K]`` (``evaluate``).
    """
    genes = np.asarray(genes, np.float32)
    if genes.ndim == 1:
        genes = genes[None]
    if genes.ndim != 2 or genes.shape[-1] != genome.N_GENES:
        raise ConfigError(f"genes must have shape [K, 53], got {genes.shape}")
    ev = evaluate(removal_batch(genes), params, config, osc)
    return Ablation(
        genes=genes,
        present=present(genes),
        full=ev.take((slice(None), 0)),
        removed=ev.take((slice(None), slice(1, None))),
    )


def concat_ablations(parts: Sequence[Ablation]) -> Ablation:
    """Several ablations (e.g. one per fitness config) as one, genomes stacked."""

    def cat(evs):
        return Evaluation(
            **{
                f.name: None
                if any(getattr(e, f.name) is None for e in evs)
                else np.concatenate([getattr(e, f.name) for e in evs])
                for f in dataclasses.fields(Evaluation)
            }
        )

    return Ablation(
        genes=np.concatenate([a.genes for a in parts]),
        present=np.concatenate([a.present for a in parts]),
        full=cat([a.full for a in parts]),
        removed=cat([a.removed for a in parts]),
    )


# --- pruning -----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Pruning:
    """Greedy pruning of K genomes.

    Attributes:
      genes: ``[K, 53]`` the full genomes; ``pruned``: ``[K, 53]`` the minimal.
      tolerance: allowed relative fitness increase over the full network.
      limit: ``[K]`` the fitness bound, ``f + tolerance |f|``.
      order: per genome, ``(gene index 0..49, fitness after removal)`` in the
        order of removal.
      full, final: ``Evaluation`` ``[K]`` of the full and the pruned genomes.
      rounds: batched evaluations done.
    """

    genes: np.ndarray
    pruned: np.ndarray
    tolerance: float
    limit: np.ndarray
    order: list[list[tuple[int, float]]]
    full: Evaluation
    final: Evaluation
    rounds: int

    @property
    def n_full(self) -> np.ndarray:
        return present(self.genes).sum(-1)

    @property
    def n_pruned(self) -> np.ndarray:
        return present(self.pruned).sum(-1)


def check_tolerance(tolerance) -> float:
    if not (isinstance(tolerance, int | float) and 0 < tolerance < 1):
        raise ConfigError(f"tolerance must be in (0, 1), got {tolerance!r}")
    return float(tolerance)


def prune(
    genes,
    tolerance: float = DEFAULT_TOLERANCE,
    params=None,
    config=None,
    osc=None,
    *,
    keep_walking: bool = True,
    log: Callable[[str], None] | None = None,
) -> Pruning:
    """Greedily remove the least important connection of each of ``genes[K, 53]``.

    Each round evaluates every single removal of every genome still being
    pruned as one batch ``[K, 51, 53]`` and removes, per genome, the
    connection whose removal gives the lowest fitness, if that fitness stays
    within ``f_full + tolerance * |f_full|`` and (with ``keep_walking``, when
    the full genome walks) the walk still walks. A genome stops at the first
    round without such a removal; connections are only ever removed.
    """
    tolerance = check_tolerance(tolerance)
    genes = np.asarray(genes, np.float32)
    if genes.ndim == 1:
        genes = genes[None]
    if genes.ndim != 2 or genes.shape[-1] != genome.N_GENES:
        raise ConfigError(f"genes must have shape [K, 53], got {genes.shape}")
    k = len(genes)
    current = genes.copy()
    order: list[list[tuple[int, float]]] = [[] for _ in range(k)]
    full = None
    done = np.zeros(k, bool)
    rounds = 0
    while not done.all():
        ev = evaluate(removal_batch(current), params, config, osc)
        rounds += 1
        if full is None:
            full = ev.take((slice(None), 0))
            limit = full.fitness + tolerance * np.abs(full.fitness)
            done = full.fitness >= fitness.WORST_FITNESS
            need_walk = full.walks & keep_walking
        cand = ev.take((slice(None), slice(1, None)))
        ok = (
            present(current)
            & (cand.fitness <= limit[:, None])
            & (cand.fitness < fitness.WORST_FITNESS)
            & (cand.walks | ~need_walk[:, None])
            & ~done[:, None]
        )
        pick = np.argmin(np.where(ok, cand.fitness, np.inf), axis=-1)
        step = ok.any(-1)
        for i in np.nonzero(step)[0]:
            current[i, pick[i]] = 0.0
            order[i].append((int(pick[i]), float(cand.fitness[i, pick[i]])))
        done |= ~step
        if log is not None:
            log(
                f"pruning round {rounds}: {int(step.sum())} of {k} genomes removed "
                f"a connection; connections left {present(current).sum(-1).tolist()}"
            )
    final = evaluate(np.stack([genes, current], axis=1), params, config, osc)
    return Pruning(
        genes=genes,
        pruned=current,
        tolerance=tolerance,
        limit=limit,
        order=order,
        full=final.take((slice(None), 0)),
        final=final.take((slice(None), 1)),
        rounds=rounds,
    )


# --- across runs -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Structure:
    """Connections over R genomes (the best of R runs).

    Attributes:
      labels: R names.
      present: ``bool[R, 50]``; ``relative_importance``: ``[R, 50]``.
      walks: ``bool[R]`` which genomes walk.
      frequency: ``[50]`` fraction of the R genomes that have each connection.
      mean_importance: ``[50]`` mean relative importance where present (NaN
        where never present).
      shared: gene indices present in every walking genome.
      core: gene indices whose removal costs more than ``tolerance`` of the
        fitness in every walking genome.
      tolerance: the threshold of ``core``.
    """

    labels: list[str]
    present: np.ndarray
    relative_importance: np.ndarray
    walks: np.ndarray
    frequency: np.ndarray
    mean_importance: np.ndarray
    shared: list[int]
    core: list[int]
    tolerance: float


def structure(
    ablation: Ablation, labels: Sequence[str], tolerance: float = DEFAULT_TOLERANCE
) -> Structure:
    """Presence and importance of each connection over an ablation's genomes."""
    tolerance = check_tolerance(tolerance)
    pres, rel = ablation.present, ablation.relative_importance
    walks = ablation.full.walks
    count = pres.sum(0)
    total = np.where(pres, rel, 0.0).sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    rows = walks if walks.any() else np.zeros_like(walks)
    shared = np.nonzero(pres[rows].all(0))[0] if rows.any() else np.array([], int)
    important = pres & (rel > tolerance)
    core = np.nonzero(important[rows].all(0))[0] if rows.any() else np.array([], int)
    return Structure(
        labels=list(labels),
        present=pres,
        relative_importance=rel,
        walks=walks,
        frequency=count / max(len(pres), 1),
        mean_importance=mean,
        shared=[int(g) for g in shared],
        core=[int(g) for g in core],
        tolerance=tolerance,
    )


def across_runs(
    genes, labels: Sequence[str], tolerance=DEFAULT_TOLERANCE, params=None,
    config=None, osc=None,
) -> Structure:  # fmt: skip
    """``structure`` of ``ablate(genes[R, 53])``: the R genomes in one batch."""
    return structure(ablate(genes, params, config, osc), labels, tolerance)
