"""A plain numpy twin of the whole evaluation chain, for checks and baselines.

genes -> Table I / Eq. (7) decode -> Matsuoka oscillator (Eqs. 1-3, RK4 with
substeps) -> joint targets (Eqs. 4-6) -> planar kinematic walker -> fitness
terms (Eqs. 8-12) and Eq. (13), written again from the equations and the
documented behaviour of ``cpgevo.oscillator``, ``cpgevo.gait``,
``cpgevo.walker2d`` and ``cpgevo.fitness`` (their module docstrings), without
calling any of their functions: it is an independent check of them. Only data
is shared: ``genome.TABLE_I`` and the robot's numbers (``walker2d.geometry()``
arrays), and the settings objects (``FitnessConfig``, ``FitnessParams``,
``OscillatorParams``) are read for their numbers.

Two entry points:

- ``evaluate(genes[N, 53])``: vectorised over the population (arrays
  ``[N, ...]``, a Python loop over control steps only), the "straightforward
  numpy" baseline of ``benchmarks/population.py``;
- ``evaluate_one(genes[53])``: one genome at a time, as a DEAP-style
  user's fitness function would be called in a Python loop over genomes.

Both compute in ``dtype`` (float64 by default, to check the float32 JAX code;
float32 for a like-for-like speed baseline).
"""

from __future__ import annotations

import numpy as np

from cpgevo import fitness as jfitness
from cpgevo import genome, oscillator, walker2d

WORST_FITNESS = 1.0e6
CONTROL_PERIOD_S = 0.01
N_NEURONS = 12
# Initial inner states (cpgevo.oscillator): neurons 1, 3, 9 (left flexors) and
# 6, 8, 12 (right extensors) start at 0.1, every other state at 0.
X0_EXCITED = (0, 2, 8, 5, 7, 11)
SIGNS = np.array([1.0, 1.0, -1.0, 1.0, 1.0])  # Eq. (13): -w3 h


def decode(genes: np.ndarray, dtype=np.float64):
    """Eq. (7) and Table I: ``genes[N, 53]`` -> ``W[N, 12, 12]``, ``mu[N, 3]``.

    ``W[n, i, j]`` is the weight from source j to destination i; Table I's
    rows are sources, so the gene of ``W[i, j]`` is ``TABLE_I[j, i]``.
    """
    genes = np.asarray(genes, dtype)
    gene_of = genome.TABLE_I.T  # [dst, src], 1-based, 0 = no connection
    weights = np.maximum(genes[:, :50], 0.0)  # a gene <= 0: no connection
    padded = np.concatenate([np.zeros((len(genes), 1), dtype), weights], axis=1)
    return padded[:, gene_of], genes[:, 50:53].copy()


def _oscillator_step(W, x, v, osc):
    """One 0.01 s control cycle: ``n_substeps`` RK4 steps of Eqs. (1)-(2)."""
    h, tau_i, tau_a = float(osc.dt), float(osc.tau_inner), float(osc.tau_adapt)
    b, s = float(osc.b), float(osc.tonic)

    def f(x, v):
        y = np.maximum(x, 0.0)
        inhibition = np.matmul(W, y[:, :, None])[:, :, 0]
        return (-x - inhibition + s - b * v) / tau_i, (y - v) / tau_a

    for _ in range(osc.n_substeps):
        if osc.method == "euler":
            dx, dv = f(x, v)
            x, v = x + h * dx, v + h * dv
            continue
        k1x, k1v = f(x, v)
        k2x, k2v = f(x + 0.5 * h * k1x, v + 0.5 * h * k1v)
        k3x, k3v = f(x + 0.5 * h * k2x, v + 0.5 * h * k2v)
        k4x, k4v = f(x + h * k3x, v + h * k3v)
        x = x + (h / 6.0) * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        v = v + (h / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return x, v


def joint_angles(y, mu):
    """Eqs. (4)-(6): outputs ``y[N, 12]``, gains ``mu[N, 3]`` -> ``q[N, 2, 6]``.

    Per leg the joints are (hip yaw, hip roll, hip pitch, knee, ankle pitch,
    ankle roll); leg 0 is left. Neuron pairs (1-2, 3-4) drive the left hip
    pitch and roll, (5-6, 7-8) the right ones, 9-10 and 11-12 the knees.
    """
    theta = lambda a, g: mu[:, g] * (y[:, a] - y[:, a + 1])  # noqa: E731
    hip_pitch = np.stack([theta(0, 0), theta(4, 0)], axis=1)
    # The right roll joint turns the other way for the same (mirrored) motion.
    hip_roll = np.stack([theta(2, 1), -theta(6, 1)], axis=1)
    knee_flexion = np.stack([theta(8, 2), theta(10, 2)], axis=1)
    hip_pitch = np.clip(hip_pitch, -np.pi / 2, np.pi / 2)
    hip_roll = np.clip(hip_roll, -np.pi / 4, np.pi / 4)
    knee = np.clip(-knee_flexion, -np.pi / 2, 0.0)  # our knee bends negative
    return np.stack(
        [
            np.zeros_like(knee),
            hip_roll,
            hip_pitch,
            knee,
            -(hip_pitch + knee),  # Eq. (5): sole parallel to the floor
            -hip_roll,  # Eq. (6)
        ],
        axis=-1,
    )


class Legs:
    """Forward kinematics of both legs from the trunk origin, trunk upright."""

    def __init__(self, geom: walker2d.Geometry, dtype=np.float64):
        self.dtype = dtype
        cast = lambda a: np.asarray(a, dtype)  # noqa: E731
        self.offsets, self.sole_offset = cast(geom.offsets), cast(geom.sole)
        self.mass, self.link_com = cast(geom.mass), cast(geom.com)
        self.trunk_moment = cast(geom.trunk_mass * np.asarray(geom.trunk_com))
        self.total_mass = float(geom.total_mass)
        # Rodrigues: R(angle) = I + sin(angle) K + (1 - cos(angle)) K^2.
        axes = np.asarray(geom.axes, np.float64)
        K = np.zeros(axes.shape[:-1] + (3, 3))
        K[..., 0, 1], K[..., 0, 2] = -axes[..., 2], axes[..., 1]
        K[..., 1, 0], K[..., 1, 2] = axes[..., 2], -axes[..., 0]
        K[..., 2, 0], K[..., 2, 1] = -axes[..., 1], axes[..., 0]
        self.K, self.KK = cast(K), cast(K @ K)  # [2, 6, 3, 3]

    def __call__(self, q):
        """``q[N, 2, 6]`` -> (sole[N, 2, 3], ankle[N, 2, 3], com[N, 3])."""
        n = q.shape[0]
        eye = np.eye(3, dtype=self.dtype)
        rot = np.broadcast_to(eye, (n, 2, 3, 3))
        pos = np.zeros((n, 2, 3), self.dtype)
        moment = np.zeros((n, 2, 3), self.dtype)
        s, c1 = np.sin(q)[..., None, None], 1.0 - np.cos(q)[..., None, None]
        for k in range(6):
            pos = pos + np.matmul(rot, self.offsets[:, k, :, None])[..., 0]
            if k == 4:
                ankle = pos  # the ankle pitch joint
            joint_rot = eye + s[:, :, k] * self.K[:, k] + c1[:, :, k] * self.KK[:, k]
            rot = np.matmul(rot, joint_rot)
            com = pos + np.matmul(rot, self.link_com[:, k, :, None])[..., 0]
            moment = moment + self.mass[:, k, None] * com
        sole = pos + np.matmul(rot, self.sole_offset[:, :, None])[..., 0]
        com = (self.trunk_moment + moment.sum(axis=1)) / self.total_mass
        return sole, ankle, com


def _pick(pair, side):
    """``pair[n, side[n]]`` for ``pair[N, 2, ...]``."""
    return np.where((side == 1).reshape((-1,) + (1,) * (pair.ndim - 2)),
                    pair[:, 1], pair[:, 0])  # fmt: skip


def evaluate(genes, config=None, params=None, osc=None, robot=None,
             dtype=np.float64, diagnostics=None):  # fmt: skip
    """Fitness of a population, numpy, vectorised over genomes.

    Args:
      genes: ``[N, 53]``.
      config, params, osc: ``cpgevo.fitness.FitnessConfig``,
        ``FitnessParams``, ``cpgevo.oscillator.OscillatorParams`` (defaults
        as in ``fitness.evaluate_population``); only their numbers are read.
      robot: a ``cpgevo.robot.Robot`` (default ``cpgevo/assets/humanoid.xml``).
      dtype: float dtype of the computation.
      diagnostics: a dict, or None; if a dict, ``"switch_margin"`` is set to
        ``[N]``, the smallest ``|z|`` of a descending swing foot when the
        support-switch test was made: a margin near float32's resolution
        (about 1e-7 m) means the walk can switch support one step earlier or
        later under another rounding.

    Returns:
      ``(fitness[N], terms[N, 5])`` as numpy arrays; invalid genomes or walks
      get ``WORST_FITNESS`` and zero terms.
    """
    config = jfitness.default_config() if config is None else config
    params = jfitness.default_params() if params is None else params
    osc = oscillator.default_params() if osc is None else osc
    weights = np.asarray(params.weights, np.float64)
    d_v, d_l = float(params.desired_speed), float(params.desired_step_length)
    h_cap = float(params.step_height_cap)
    legs = Legs(walker2d.geometry(robot), dtype)

    genes = np.asarray(genes, dtype)
    n = genes.shape[0]
    finite_genes = np.all(np.isfinite(genes), axis=1)
    W, mu = decode(np.where(finite_genes[:, None], genes, 0.0), dtype)
    x = np.zeros((n, N_NEURONS), dtype)
    x[:, X0_EXCITED] = 0.1
    v = np.zeros((n, N_NEURONS), dtype)

    # Walker start: trunk above the origin, the lower sole is the support.
    sole, _, _ = legs(joint_angles(np.maximum(x, 0.0), mu))
    support = np.where(sole[:, 1, 2] < sole[:, 0, 2], 1, 0)
    trunk = np.zeros((n, 3), dtype)
    trunk[:, 2] = -_pick(sole, support)[:, 2]
    anchor = trunk + _pick(sole, support)
    swing_z = trunk[:, 2] + _pick(sole, 1 - support)[:, 2]

    zeros = lambda: np.zeros(n, dtype)  # noqa: E731
    speed, speed_err, step_err, n_taken = zeros(), zeros(), zeros(), zeros()
    swing_max, height, com_lat, com_fwd = zeros(), zeros(), zeros(), zeros()
    finite = np.ones(n, bool)
    margin = np.full(n, np.inf)
    gain = min(CONTROL_PERIOD_S / config.speed_filter_s, 1.0)
    gain = gain if config.speed_filter_s else 1.0

    for t in range(config.warmup_steps + config.n_steps):
        x, v = _oscillator_step(W, x, v, osc)
        sole, ankle, com = legs(joint_angles(np.maximum(x, 0.0), mu))
        # Trunk hangs from the support foot; the swing foot follows.
        other = 1 - support
        trunk_new = anchor - _pick(sole, support)
        swing = trunk_new + _pick(sole, other)
        switched = (swing[:, 2] <= 0.0) & (swing[:, 2] < swing_z)
        descending = swing[:, 2] < swing_z
        margin = np.where(descending, np.minimum(margin, np.abs(swing[:, 2])), margin)
        put_down = swing.copy()
        put_down[:, 2] = 0.0
        step_length = np.where(switched, put_down[:, 0] - anchor[:, 0], 0.0)
        anchor = np.where(switched[:, None], put_down, anchor)
        support = np.where(switched, other, support)
        trunk_new = np.where(
            switched[:, None], anchor - _pick(sole, support), trunk_new
        )
        swing = trunk_new + _pick(sole, 1 - support)
        swing_ankle = trunk_new + _pick(ankle, 1 - support)
        raw_speed = (trunk_new[:, 0] - trunk[:, 0]) / CONTROL_PERIOD_S
        trunk, swing_z = trunk_new, swing[:, 2]
        com = trunk + com

        # Fitness sums (Eqs. 8-12). The speed filter, the swing's running
        # maximum and the finiteness check run during the warm-up too.
        speed = speed + gain * (raw_speed - speed)
        # Eq. (10): height of the swing foot while the trunk is behind its
        # ankle; the maximum over the swing that ends now is scored, capped.
        behind = trunk[:, 0] < swing_ankle[:, 0]
        now = np.where(behind, swing[:, 2], 0.0)
        ended = np.minimum(swing_max, h_cap)
        swing_max = np.where(switched, now, np.maximum(swing_max, now))
        finite &= np.all(np.isfinite(trunk), axis=1)
        if t < config.warmup_steps:
            continue
        speed_err += np.abs(d_v - speed)
        step_err += np.where(switched, np.abs(d_l - step_length), 0.0)
        n_taken += switched
        height += np.where(switched, ended, 0.0)
        com_lat += np.abs(com[:, 1] - anchor[:, 1])
        com_fwd += np.abs(com[:, 0] - anchor[:, 0])

    if diagnostics is not None:
        diagnostics["switch_margin"] = margin
    T = config.n_steps
    with np.errstate(invalid="ignore", divide="ignore"):
        terms = np.stack(
            [
                speed_err / T,
                np.where(n_taken > 0, step_err / np.maximum(n_taken, 1), abs(d_l)),
                height / np.maximum(n_taken, 1),
                com_lat / T,
                com_fwd / T,
            ],
            axis=1,
        )
        f = terms @ (weights * SIGNS).astype(dtype)
    valid = finite_genes & finite & np.all(np.isfinite(terms), axis=1)
    valid &= np.isfinite(f)
    return np.where(valid, f, WORST_FITNESS), np.where(valid[:, None], terms, 0.0)


def evaluate_one(genes, config=None, params=None, osc=None, robot=None,
                 dtype=np.float64):  # fmt: skip
    """One genome ``genes[53]`` -> ``(fitness, terms[5])``: a DEAP-style call.

    The same numpy code with a population of one: a user who evaluates genome
    by genome pays numpy's per-call overhead on tiny arrays every step.
    """
    f, terms = evaluate(np.asarray(genes)[None], config, params, osc, robot, dtype)
    return float(f[0]), terms[0]
