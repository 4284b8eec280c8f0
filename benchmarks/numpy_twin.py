"""A plain numpy twin of the whole evaluation chain, for checks and baselines.

genes -> Table I / Eq. (7) decode -> Matsuoka oscillator (Eqs. 1-3, RK4 with
substeps) -> joint targets (Eqs. 4-6, under a joint reading, with the hips
opened so the feet never cross) -> planar kinematic walker -> the cart-table
ZMP of a low-passed CoM -> fitness terms (Eqs. 8-12 and the ZMP term) and
Eq. (13), written again from the equations and the documented behaviour of
``cpgevo.cpg.oscillator``, ``cpgevo.cpg.gait``, ``cpgevo.planar.walker2d`` and
``cpgevo.planar.fitness`` (their module docstrings), without calling any of their
functions: it is an independent check of them. Only data is shared:
``genome.TABLE_I`` and the robot's numbers (``walker2d.geometry()`` arrays),
and the settings objects (``FitnessConfig``, ``FitnessParams``,
``OscillatorParams``) are read for their numbers and the reading's name.

Where the twin takes another road than the JAX code, on purpose:

- joint readings are its own table (:data:`READINGS`, from the gait module's
  docstring), not ``gait.READINGS``;
- the crossing rule's lateral sole position comes from the twin's own chain
  (the unrolled leg's vector from the hip roll joint to the ankle roll joint,
  turned by the roll axis), and the opening is shared between the legs in
  closed form from each leg's capacity, not by two passes of clipped moves;
- the distance to the double-support polygon (the hull of both soles) is the
  exact minimum over the few points where it can be, not a ternary search.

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

from cpgevo.cpg import genome, oscillator
from cpgevo.planar import fitness as jfitness
from cpgevo.planar import walker2d

WORST_FITNESS = 1.0e6
CONTROL_PERIOD_S = 0.01
N_NEURONS = 12
# Initial inner states (cpgevo.cpg.oscillator): neurons 1, 3, 9 (left flexors) and
# 6, 8, 12 (right extensors) start at 0.1, every other state at 0.
X0_EXCITED = (0, 2, 8, 5, 7, 11)
SIGNS = np.array([1.0, 1.0, -1.0, 1.0, 1.0, 1.0])  # Eq. (13): -w3 h; + w6 ZMP
N_TERMS = len(SIGNS)
GRAVITY = 9.81
HIP_ROLL_MAX = np.pi / 4
# Joint readings (cpgevo.cpg.gait's docstring), 0-based neurons: for hip pitch and
# for hip roll, the first neuron of the (flexor, extensor) pair of the left and
# of the right leg; then which gain gene (0 = G51, 1 = G52) scales pitch, roll.
READINGS = {
    "section3a": ((2, 6), (0, 4), 1, 0),  # Section III.A: G51 is hip-x (roll)
    "section3a-g51": ((2, 6), (0, 4), 0, 1),
    "abstract": ((0, 4), (2, 6), 0, 1),  # the abstract's order, the old reading
}
# A leg whose sole hardly moves sideways when it rolls (|dy/d sin(roll)| below
# this, m) is left as it is: the other leg opens instead.
STUCK_LEG = 1e-4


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


def joint_angles(y, mu, reading: str = "section3a"):
    """Eqs. (4)-(6): outputs ``y[N, 12]``, gains ``mu[N, 3]`` -> ``q[N, 2, 6]``.

    Per leg the joints are (hip yaw, hip roll, hip pitch, knee, ankle pitch,
    ankle roll); leg 0 is left. ``reading`` names the neuron pairs and gains
    of hip pitch and hip roll (:data:`READINGS`); neurons 9-10 and 11-12
    drive the knees with gene 53 whatever the reading. Feet may cross here:
    :meth:`Legs.keep_apart` opens the hips.
    """
    if reading not in READINGS:
        raise ValueError(f"unknown joint reading {reading!r}")
    (pitch_l, pitch_r), (roll_l, roll_r), pitch_gain, roll_gain = READINGS[reading]
    theta = lambda a, g: mu[:, g] * (y[:, a] - y[:, a + 1])  # noqa: E731
    hip_pitch = np.stack([theta(pitch_l, pitch_gain), theta(pitch_r, pitch_gain)], 1)
    # The right roll joint turns the other way for the same (mirrored) motion.
    hip_roll = np.stack([theta(roll_l, roll_gain), -theta(roll_r, roll_gain)], 1)
    knee_flexion = np.stack([theta(8, 2), theta(10, 2)], axis=1)
    hip_pitch = np.clip(hip_pitch, -np.pi / 2, np.pi / 2)
    hip_roll = np.clip(hip_roll, -HIP_ROLL_MAX, HIP_ROLL_MAX)
    knee = np.clip(-knee_flexion, -np.pi / 2, 0.0)  # our knee bends negative
    return _level(hip_pitch, hip_roll, knee)


def _level(hip_pitch, hip_roll, knee):
    """Per-leg joints ``[N, 2, 6]`` with the soles kept level (Eqs. 5-6)."""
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
        # Frontal plane, for the crossing rule. With level soles the sole is
        # the ankle roll joint plus the sole offset, unrotated; below the hip
        # roll joint the leg is a chain in its own x-z plane (pitch axes along
        # y, no lateral offsets), turned as a whole by the roll angle r about
        # the roll axis a = (+-1, 0, 0): a vector v of that plane goes to
        # lateral sin(r) (a x v)_y = -a_x v_z sin(r). So a sole's lateral
        # position is base_y + sin(r) * reach(pitch, knee), exactly.
        off = np.asarray(geom.offsets, np.float64)
        if not (
            np.allclose(np.abs(axes[:, 1]), [1, 0, 0])
            and np.allclose(np.abs(axes[:, 2:5]), [0, 1, 0])
            and np.allclose(off[:, 2:, 1], 0.0)
        ):
            raise ValueError("the crossing rule needs the documented leg layout")
        self.roll_axis_x = cast(axes[:, 1, 0])  # [2]: +-1
        # yaw joint + roll joint (yaw = 0) + the sole's lateral offset.
        self.base_y = cast(off[:, 0, 1] + off[:, 1, 1] + geom.sole[:, 1])
        self.half_width = float(geom.foot_half_size[1])
        self.standing_gap = float(
            self.base_y[0] - self.base_y[1] - 2.0 * self.half_width
        )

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

    def _rotation(self, k, angle):
        """Rodrigues rotations ``[N, 2, 3, 3]`` of joint ``k`` by ``angle[N, 2]``."""
        s = np.sin(angle)[..., None, None]
        c1 = 1.0 - np.cos(angle)[..., None, None]
        return np.eye(3, dtype=self.dtype) + s * self.K[:, k] + c1 * self.KK[:, k]

    def reach(self, q):
        """``d y_sole / d sin(hip roll)`` per leg ``[N, 2]`` (m), soles level."""
        # The unrolled chain from the hip roll joint to the ankle roll joint.
        rot = self._rotation(2, q[..., 2])
        v = self.offsets[:, 2] + np.matmul(rot, self.offsets[:, 3, :, None])[..., 0]
        rot = np.matmul(rot, self._rotation(3, q[..., 3]))
        v = v + np.matmul(rot, self.offsets[:, 4, :, None])[..., 0]
        rot = np.matmul(rot, self._rotation(4, q[..., 4]))
        v = v + np.matmul(rot, self.offsets[:, 5, :, None])[..., 0]
        return -self.roll_axis_x * v[..., 2]

    def sole_gap(self, q):
        """Lateral gap ``[N]`` (m) between the two sole rectangles."""
        y = self.base_y + self.reach(q) * np.sin(q[..., 1])
        return (y[:, 0] - self.half_width) - (y[:, 1] + self.half_width)

    def keep_apart(self, q, min_gap):
        """The crossing rule: ``q[N, 2, 6]`` with the hip rolls opened so that
        the soles keep ``min_gap`` (m) apart; returns ``(q, opened[N])``.

        The missing gap is shared half and half; a leg that cannot take its
        half (roll limit, or a leg that hardly moves sideways) leaves the rest
        to the other. Legs already ``min_gap`` apart are not touched.
        """
        reach = self.reach(q)  # [N, 2]
        sin_roll = np.sin(q[..., 1])
        y = self.base_y + reach * sin_roll
        deficit = min_gap - ((y[:, 0] - self.half_width) - (y[:, 1] + self.half_width))
        opened = deficit > 0
        if not np.any(opened):
            return q, opened
        lim = float(np.sin(HIP_ROLL_MAX))
        movable = np.abs(reach) > STUCK_LEG
        # How far each sole can still move outward (+y left, -y right), m.
        outward = np.array([1.0, -1.0], self.dtype)
        capacity = np.abs(reach) * lim - outward * reach * sin_roll
        capacity = np.where(movable, np.maximum(capacity, 0.0), 0.0)
        half = 0.5 * deficit
        share = np.stack(
            [
                np.minimum(capacity[:, 0], deficit - np.minimum(half, capacity[:, 1])),
                np.minimum(capacity[:, 1], deficit - np.minimum(half, capacity[:, 0])),
            ],
            axis=1,
        )
        new_sin = sin_roll + outward * share / np.where(movable, reach, 1.0)
        new_roll = np.arcsin(np.clip(new_sin, -lim, lim))
        roll = np.where(opened[:, None] & movable, new_roll, q[..., 1])
        return _level(q[..., 2], roll, q[..., 3]), opened


def _box_distance(d, half):
    """Distance ``[N]`` from ``d[N, 2]`` (relative to a rectangle's centre) to
    the rectangle of half size ``half[2]``."""
    e = np.maximum(np.abs(d) - half, 0.0)
    return np.sqrt(np.sum(e * e, axis=-1))


def hull_distance(p, a, b, half):
    """Distance ``[N]`` from ``p[N, 2]`` to the convex hull of two equal
    axis-aligned rectangles centred at ``a[N, 2]`` and ``b[N, 2]``.

    The hull is the rectangle swept along the segment, so the distance is
    ``min_t box(p - a - t (b - a))`` for t in [0, 1]; the squared box
    distance is a convex quadratic in t between the (at most four) values of
    t where a coordinate crosses the rectangle's edge, so the minimum is at
    t = 0, 1, one of those, or the stationary point of one of the four
    quadratics (one per sign of the two coordinates): all are tried.
    """
    r, d = p - a, b - a
    dd = np.sum(d * d, axis=-1)
    safe = lambda x: np.where(x == 0, 1.0, x)  # noqa: E731
    ts = [np.zeros_like(dd), np.ones_like(dd)]
    for i in (0, 1):
        for s in (-1.0, 1.0):
            ts.append((r[:, i] - s * half[i]) / safe(d[:, i]))
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            ex, ey = r[:, 0] - sx * half[0], r[:, 1] - sy * half[1]
            ts.append((d[:, 0] * ex + d[:, 1] * ey) / safe(dd))
    best = None
    for t in ts:
        t = np.clip(t, 0.0, 1.0)
        dist = _box_distance(r - t[:, None] * d, half)
        best = dist if best is None else np.minimum(best, dist)
    return best


def _pick(pair, side):
    """``pair[n, side[n]]`` for ``pair[N, 2, ...]``."""
    return np.where((side == 1).reshape((-1,) + (1,) * (pair.ndim - 2)),
                    pair[:, 1], pair[:, 0])  # fmt: skip


def evaluate(genes, config=None, params=None, osc=None, robot=None,
             dtype=np.float64, diagnostics=None):  # fmt: skip
    """Fitness of a population, numpy, vectorised over genomes.

    Args:
      genes: ``[N, 53]``.
      config, params, osc: ``cpgevo.planar.fitness.FitnessConfig``,
        ``FitnessParams``, ``cpgevo.cpg.oscillator.OscillatorParams`` (defaults
        as in ``fitness.evaluate_population``); only their numbers (and the
        reading's name) are read.
      robot: a ``cpgevo.model.robot.Robot`` (default: the package's
        ``cpgevo/model/assets/humanoid.xml``).
      dtype: float dtype of the computation.
      diagnostics: a dict, or None; if a dict, it gets ``[N]`` arrays:
        ``"switch_margin"``, the smallest ``|z|`` of a descending swing foot
        when the support-switch test was made (a margin near float32's
        resolution, about 1e-7 m, means the walk can switch support one step
        earlier or later under another rounding); ``"crossing_steps"``, the
        control steps (warm-up included) at which the crossing rule opened
        the hips; ``"double_support_steps"``, the scored steps in double
        support.

    Returns:
      ``(fitness[N], terms[N, 6])`` as numpy arrays; invalid genomes or walks
      get ``WORST_FITNESS`` and zero terms.
    """
    config = jfitness.default_config() if config is None else config
    params = jfitness.default_params() if params is None else params
    osc = oscillator.default_params() if osc is None else osc
    weights = np.asarray(params.weights, np.float64)
    if weights.shape != (N_TERMS,):
        raise ValueError(f"weights must have {N_TERMS} entries, got {weights.shape}")
    d_v, d_l = float(params.desired_speed), float(params.desired_step_length)
    h_cap = float(params.step_height_cap)
    geom = walker2d.geometry(robot)
    legs = Legs(geom, dtype)
    reading = config.reading
    min_gap = float(config.foot_clearance)
    if not 0.0 <= min_gap < legs.standing_gap:
        raise ValueError(
            f"foot_clearance must be in [0, {legs.standing_gap}) m, got {min_gap}"
        )
    omega = 2.0 * np.pi * float(config.zmp_filter_hz)
    down = float(config.double_support_height)
    sole_half = np.asarray(geom.foot_half_size[:2], dtype)

    genes = np.asarray(genes, dtype)
    n = genes.shape[0]
    finite_genes = np.all(np.isfinite(genes), axis=1)
    W, mu = decode(np.where(finite_genes[:, None], genes, 0.0), dtype)
    x = np.zeros((n, N_NEURONS), dtype)
    x[:, X0_EXCITED] = 0.1
    v = np.zeros((n, N_NEURONS), dtype)

    def targets(x):
        q = joint_angles(np.maximum(x, 0.0), mu, reading)
        return legs.keep_apart(q, min_gap)

    # Walker start: trunk above the origin, the lower sole is the support.
    q, opened = targets(x)
    crossing_steps = opened.astype(np.int64)
    sole, _, com = legs(q)
    support = np.where(sole[:, 1, 2] < sole[:, 0, 2], 1, 0)
    trunk = np.zeros((n, 3), dtype)
    trunk[:, 2] = -_pick(sole, support)[:, 2]
    anchor = trunk + _pick(sole, support)
    swing_z = trunk[:, 2] + _pick(sole, 1 - support)[:, 2]
    # The ZMP's CoM filter starts at rest on the start pose's CoM.
    com_f, com_fv = trunk + com, np.zeros((n, 3), dtype)

    zeros = lambda: np.zeros(n, dtype)  # noqa: E731
    speed, speed_err, step_err, n_taken = zeros(), zeros(), zeros(), zeros()
    swing_max, height, com_lat, com_fwd = zeros(), zeros(), zeros(), zeros()
    zmp_out = zeros()
    n_double = np.zeros(n, np.int64)
    finite = np.ones(n, bool)
    margin = np.full(n, np.inf)
    gain = min(CONTROL_PERIOD_S / config.speed_filter_s, 1.0)
    gain = gain if config.speed_filter_s else 1.0

    for t in range(config.warmup_steps + config.n_steps):
        x, v = _oscillator_step(W, x, v, osc)
        q, opened = targets(x)
        crossing_steps += opened
        sole, ankle, com = legs(q)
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

        # ZMP: c_f'' = omega^2 (c - c_f) - 2 omega c_f' (critically damped),
        # semi-implicit Euler; p = c_f - (c_f,z / g) c_f'' on the floor.
        com_fa = omega * omega * (com - com_f) - 2.0 * omega * com_fv
        com_fv = com_fv + CONTROL_PERIOD_S * com_fa
        com_f = com_f + CONTROL_PERIOD_S * com_fv
        zmp = com_f[:, :2] - (com_f[:, 2:3] / GRAVITY) * com_fa[:, :2]
        double = swing[:, 2] <= down  # the swing sole counts as down
        on_support = _box_distance(zmp - anchor[:, :2], sole_half)
        on_both = hull_distance(zmp, anchor[:, :2], swing[:, :2], sole_half)
        outside = np.where(double, on_both, on_support)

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
        zmp_out += outside
        n_double += double

    if diagnostics is not None:
        diagnostics["switch_margin"] = margin
        diagnostics["crossing_steps"] = crossing_steps
        diagnostics["double_support_steps"] = n_double
    T = config.n_steps
    with np.errstate(invalid="ignore", divide="ignore"):
        terms = np.stack(
            [
                speed_err / T,
                np.where(n_taken > 0, step_err / np.maximum(n_taken, 1), abs(d_l)),
                height / np.maximum(n_taken, 1),
                com_lat / T,
                com_fwd / T,
                zmp_out / T,
            ],
            axis=1,
        )
        f = terms @ (weights * SIGNS).astype(dtype)
    valid = finite_genes & finite & np.all(np.isfinite(terms), axis=1)
    valid &= np.isfinite(f)
    return np.where(valid, f, WORST_FITNESS), np.where(valid[:, None], terms, 0.0)


def evaluate_one(genes, config=None, params=None, osc=None, robot=None,
                 dtype=np.float64):  # fmt: skip
    """One genome ``genes[53]`` -> ``(fitness, terms[6])``: a DEAP-style call.

    The same numpy code with a population of one: a user who evaluates genome
    by genome pays numpy's per-call overhead on tiny arrays every step.
    """
    f, terms = evaluate(np.asarray(genes)[None], config, params, osc, robot, dtype)
    return float(f[0]), terms[0]
