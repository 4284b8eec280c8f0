"""The gait controller: a genome's network -> oscillator -> leg joint targets.

One 0.01 s control cycle of the paper's pipeline: the Matsuoka oscillator of
Eqs. (1)-(3) advances one cycle (``oscillator.step_control``) and its outputs
become the 12 leg joint targets of Eqs. (4)-(6) (``gait.leg_targets``, with
the joint reading and, given the feet, the crossing rule). ``W`` and ``mu``
are a genome's decoding (Eq. 7, ``genome.decode``).

The planar walker (``walker2d.walk_start`` / ``walk_step``), the 3-D MJX
environment's legs (``humanoid.HumanoidEnv.targets``) and the screening's
servo targets (``walk3d.servo_targets``) all run this one controller, so the same genes
give the same targets everywhere. Like ``oscillator``, ``genome`` and
``gait``, it needs only jax and numpy: the walker and the humanoid both
import it, never each other.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.cpg import gait, genome, oscillator
from cpgevo.errors import ConfigError


@dataclasses.dataclass(frozen=True, eq=False)
class Controller:
    """The oscillator and the joint reading a genome is run with.

    Attributes:
      osc: the oscillator's constants and integrator (Table II).
      reading: a ``gait.Reading`` or its name (``gait.READINGS``).
      feet: the crossing rule's ``gait.FootGeometry``; None applies no rule.
    """

    osc: oscillator.OscillatorParams = dataclasses.field(
        default_factory=oscillator.default_params
    )
    reading: str | gait.Reading = gait.DEFAULT_READING
    feet: gait.FootGeometry | None = None

    @staticmethod
    def decode(genes: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``genes[53]`` to the network ``W[12, 12]`` and gains ``mu[3]``."""
        return genome.decode(genes)

    def joint_targets(self, y: jax.Array, mu: jax.Array) -> jax.Array:
        """Eqs. (4)-(6): outputs ``y[..., 12]`` to targets ``q[..., 12]`` (rad)."""
        return gait.leg_targets(y, mu, self.reading, self.feet)

    def start(self, mu: jax.Array):
        """``(osc_state, q0[12])``: the oscillator's documented start state
        (``oscillator.default_state``) and the start pose it gives."""
        osc_state = oscillator.default_state()
        return osc_state, self.joint_targets(oscillator.output(osc_state.x), mu)

    def step(self, W: jax.Array, mu: jax.Array, osc_state):
        """One 0.01 s control cycle: ``(osc_state, y[12], q[12])``."""
        osc_state, y = oscillator.step_control(W, self.osc, osc_state)
        return osc_state, y, self.joint_targets(y, mu)

    def rollout(self, W: jax.Array, mu: jax.Array, n_steps: int) -> jax.Array:
        """Targets ``q[n_steps, 12]`` after each of ``n_steps`` cycles from
        the start state (one ``lax.scan``)."""

        def body(s, _):
            s, _, q = self.step(W, mu, s)
            return s, q

        osc_state = oscillator.default_state()
        return jax.lax.scan(body, osc_state, None, length=n_steps)[1]

    def rollout_genes(self, genes: jax.Array, n_steps: int) -> jax.Array:
        """Targets ``q[N, n_steps, 12]`` of ``genes[N, 53]``, the genomes
        :data:`ROLLOUT_WIDTH` at a time (a vmap of that width inside a
        ``lax.map``, the last group padded), so the per-genome code does not
        depend on how many genomes come together (a vmap of N lets XLA
        vectorise differently per width, about 1 ulp apart, and a walk in 3-D
        can turn on 1e-8 rad); fewer than :data:`ROLLOUT_WIDTH` genomes go one
        at a time (``lax.map``). Measured on the development CPU (AVX-512),
        both forms give the same bits for every genome of a batch, 4-5x
        faster in groups at N = 128 (docs/benchmarks.md). Not a guarantee
        across programs: a lone genome (N = 1, whose loop XLA unrolls) still
        differs by an ulp from the same genome among 16 (docs/decisions.md,
        "Beyond the paper")."""

        def one(g):
            return self.rollout(*self.decode(g), n_steps)

        return map_in_groups(one, genes)


# Genomes per vmapped group of ``Controller.rollout_genes``.
ROLLOUT_WIDTH = 8


def map_in_groups(fn, xs: jax.Array, width: int = ROLLOUT_WIDTH) -> jax.Array:
    """``fn`` over the leading axis of ``xs``, ``width`` rows at a time (a vmap
    of ``width`` inside a ``lax.map``; the last group padded with copies of
    the first row, their results dropped); fewer than ``width`` rows one at a
    time. A row's result never depends on the other rows; from ``width`` rows
    up it runs the same code whatever the batch size, and below ``width`` (the
    ``lax.map`` of one) it matched the groups to the bit where measured, which
    XLA does not promise."""
    n = xs.shape[0]
    if n < width:
        return jax.lax.map(fn, xs)
    pad = -n % width
    if pad:
        xs = jnp.concatenate([xs, jnp.broadcast_to(xs[:1], (pad,) + xs.shape[1:])])
    groups = xs.reshape((-1, width) + xs.shape[1:])
    out = jax.lax.map(jax.vmap(fn), groups)
    return out.reshape((-1,) + out.shape[2:])[:n]


class Rhythm(NamedTuple):
    """A genome's oscillator run alone (``cpgevo simulate``): the neuron outputs
    ``y[T, 12]``, the joint reading's Eq. (4) angles ``theta[T, 6]`` (rad), the
    control period ``dt`` (s), the gait period (s, NaN without a steady
    oscillation) and the left/right phase lags (fractions of a period) of hip
    pitch, hip roll and knee (empty without a period)."""

    y: np.ndarray
    theta: np.ndarray
    dt: float
    period: float
    lags: dict[str, float]


def rhythm(genes, seconds: float, reading: str = gait.DEFAULT_READING) -> Rhythm:
    """Simulate the oscillator of ``genes[53]`` for ``seconds`` (at least two
    control cycles) and measure its period and phase lags."""
    if not (seconds > 0 and np.isfinite(seconds)):
        raise ConfigError(f"--seconds must be positive, got {seconds}")
    W, mu = genome.decode(genes)
    dt = oscillator.CONTROL_PERIOD_S
    n_steps = max(int(round(seconds / dt)), 2)
    y, _ = oscillator.simulate(W, oscillator.default_params(), n_steps)
    y = np.asarray(y)
    theta = np.asarray(gait.oscillator_angles(y, mu, reading))
    period = oscillator.measure_period(theta[:, 0], dt)
    lags = {}
    if np.isfinite(period):  # a silent or hostile network has no phase
        lags = {
            name: oscillator.phase_lag(theta[:, a], theta[:, b], dt)
            for name, a, b in (("hip pitch", 0, 2), ("hip roll", 1, 3), ("knee", 4, 5))
        }
    return Rhythm(y=y, theta=theta, dt=dt, period=float(period), lags=lags)
