"""A hall of fame scored over fresh draws (``[physics] hall_of_fame``, beyond
the paper, issue 21).

With fresh draws (``physics.redraw_every``) a genome's fitness is its score on
the current block's starts and disturbances, so the best of the last block is
the best on one draw: a run that led with a walking gait for several blocks
can end on a genome that was lucky on the last one (docs/results.md, "Gaits
that keep walking"). The hall of fame keeps ``H`` genomes with their fitness
and terms summed over every draw they were walked on and the number of draws;
its order is the mean. It never feeds back into the search: the population,
the strategy's state and the metrics are those of the run without it.

At a block's start (the driver's fresh re-walk of the population) :func:`update`
takes the hall's members walked on the new draw and, as newcomers, the
population's ``H`` best of the block that ended (their scores on the old draw
and, from the re-walk, on the new one: two draws, no extra walk); a newcomer
equal to a member, or to a better newcomer, is left out (clones). The ``H``
best means stay. After the last generation the driver walks the hall and the
population on one more draw that no block used, so that every genome
returned was scored on at least two draws.

Pure ``jax.numpy`` on arrays (``ranked``: NumPy, for the host); empty slots
have ``n = 0`` (their genes are placeholders) and rank last.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def mean(total, n):
    """``total / n`` per member (the fitness, or ``[H, T]`` terms), +inf
    (fitness) or 0 (terms) where the slot is empty."""
    n = n.reshape(n.shape + (1,) * (total.ndim - n.ndim))
    fill = jnp.inf if total.ndim == 1 else 0.0
    return jnp.where(n > 0, total / jnp.maximum(n, 1), fill)


def ranked(total, n) -> tuple[np.ndarray, np.ndarray]:
    """The filled members of a hall read back on the host (a checkpoint's
    ``hof_fitness[H]`` and ``hof_n[H]``, or empty ones): their indices best
    mean first (a stable sort) and those means, float32."""
    total, n = np.asarray(total, np.float32), np.asarray(n)
    filled = np.flatnonzero(n > 0)
    means = total[filled] / n[filled]
    order = np.argsort(means, kind="stable")
    return filled[order], means[order]


def placeholders(genes_h, n, genes):
    """The hall's genes with empty slots set to ``genes[0]`` (a genome the
    evaluator walks sensibly: the walks of empty slots are discarded)."""
    return jnp.where((n > 0)[:, None], genes_h, genes[0][None, :])


def update(hall, walked, genes, old, new):
    """The hall after a draw.

    Args:
        hall: ``(genes[H, G], fitness_sum[H], terms_sum[H, T], n[H])``.
        walked: ``(fitness[H], terms[H, T])`` of the hall's genes on the new
            draw (empty slots' values are ignored).
        genes: the population, ``[N, G]``.
        old: ``(fitness[N], terms[N, T])`` of the population on the draw that
            ended.
        new: ``(fitness[N], terms[N, T])`` of the population on the new draw.

    Returns:
        The hall, best mean first (a stable sort: on a tie the member that was
        in the hall stays, then the better newcomer).
    """
    g_h, f_h, t_h, n_h = hall
    h = n_h.shape[0]
    f_w, t_w = walked
    kept = n_h > 0
    f_h = jnp.where(kept, f_h + f_w, 0.0)
    t_h = jnp.where(kept[:, None], t_h + t_w, 0.0)
    n_h = jnp.where(kept, n_h + 1, 0)

    (f_old, t_old), (f_new, t_new) = old, new
    top = jnp.argsort(f_old, stable=True)[:h]
    g_c = genes[top]
    same = jnp.all(g_c[:, None, :] == g_h[None, :, :], axis=-1) & kept[None, :]
    clone = jnp.all(g_c[:, None, :] == g_c[None, :, :], axis=-1)
    earlier = jnp.tril(jnp.ones((h, h), bool), k=-1)  # [i, j]: j before i
    fresh = ~jnp.any(same, axis=1) & ~jnp.any(clone & earlier, axis=1)
    fresh &= jnp.isfinite(f_old[top]) & jnp.isfinite(f_new[top])
    f_c = jnp.where(fresh, f_old[top] + f_new[top], 0.0)
    t_c = jnp.where(fresh[:, None], t_old[top] + t_new[top], 0.0)
    n_c = jnp.where(fresh, 2, 0).astype(n_h.dtype)

    g_all = jnp.concatenate([g_h, g_c])
    f_all, t_all = jnp.concatenate([f_h, f_c]), jnp.concatenate([t_h, t_c])
    n_all = jnp.concatenate([n_h, n_c])
    order = jnp.argsort(mean(f_all, n_all), stable=True)[:h]
    return g_all[order], f_all[order], t_all[order], n_all[order]
