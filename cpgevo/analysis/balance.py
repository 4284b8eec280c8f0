"""The arm-balance network of the paper's Section IV, Eqs. (15)-(20).

A two-layer perceptron maps the body tilt to the shoulder targets and learns
online, one step per 0.01 s control cycle, from the tilt sensor alone::

    S_j  = f(S'_j),  S'_j = sum_i x_i A[i, j] + b_j              (Eq. 15)
    O_k  = g(O'_k),  O'_k = sum_j S_j C[j, k] + b_k              (Eq. 16)
    delta_k = (d_k - g_k(O_k)) f'(O'_k)                          (Eq. 17)
    delta_j = sum_k delta_k C[j, k] f'(S'_j)                     (Eq. 18)
    C <- C + eta S delta_k^T                                     (Eq. 19)
    A <- A + eta x delta_j^T                                     (Eq. 20)

* Inputs ``x`` (m = 2): the tilt (pitch, roll) in rad, normalised to [0, 1]
  by ``x = clip(0.5 + tilt / (2 tilt_range), 0, 1)``; upright is 0.5 and
  ``tilt_range`` (default pi/2) maps to 1.
* Hidden layer (p = ``hidden``, default 6): the sigmoid f.
* Outputs (q = 2): ``O_k = output_range (2 sigma(O'_k) - 1)``, a sigmoid mapped
  to [-pi/2, pi/2]; O_0 drives both shoulder pitches, O_1 both shoulder rolls.
* The error (docs/decisions.md, reading note 7): ``d_k - g_k(O_k)`` is the
  distance of the *tilt sensor's* normalised reading in direction k from the
  desired ``d_k = 0.5``, not the network's own output. ``f'(O'_k)`` is the
  derivative of the output sigmoid, sigma(O'_k)(1 - sigma(O'_k)) (the fixed
  scale ``2 output_range`` of the mapped output is absorbed in eta).
* Eq. (20) is printed with ``s(t-1)``; the hidden layer's input is ``x(t)``,
  and ``s(t-1)`` is read as "the output of the previous layer" (the input
  layer), the standard back-propagation rule. Biases are updated as weights
  from a constant unit input (``learn_bias``); the paper lists only A and C.

The rule is SGD (learning rate eta, Table II: 0.01) on the surrogate loss
``L = -sum_k stop_gradient(e_k) sigma(O'_k)`` with ``e_k = error_sign_k (d_k -
x_k)``: its gradient is exactly minus the increments of Eqs. (19)-(20)
(tests/test_balance.py checks it by hand). eta lives in the optax state
(``optax.inject_hyperparams``), so robots with different rates vmap together.

Signs (docs/balance.md, docs/conventions.md). Pitch tilt > 0 is a forward lean
(rotation about +y), roll tilt > 0 a lean to the right (rotation about +x).
The outputs live in a "tilt frame": a positive O_k moves the arms' mass in the
direction a positive tilt k leans (arms forward for pitch; both arms to the
robot's right, a lateral CoM shift, for roll). Shifting mass that way
increases the tilt, so d tilt_k / d O_k > 0 and the rule with
``error_sign = +1`` moves the arms against the tilt: a forward lean gives
``x_0 > 0.5``, a negative error, and the arms swing back. The shoulder pitch
axis is -y for both arms (positive = forward), so both get ``+O_0``. The
shoulder roll axis is +x for both arms: a positive roll angle moves the left
arm outward (+y) and the right arm inward (+y), so both shoulder rolls get the
*same* angle ``-O_1`` (``roll_joint_sign``) to move both arms to the right.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import optax

from cpgevo.errors import ConfigError

N_INPUTS = 2  # tilt pitch, tilt roll (m)
N_OUTPUTS = 2  # arm pitch, arm roll (q)
OUTPUTS = ("arms", "ankles", "hips")


@dataclasses.dataclass(frozen=True)
class BalanceConfig:
    """Static settings of the balance network.

    Attributes:
      hidden: number of hidden sigmoid units p (the paper does not give it).
      learning_rate: eta of Eqs. (19)-(20), Table II: 0.01. The default for
        :func:`init`; each state carries its own (vmappable) value.
      desired: d_k, the desired normalised tilt reading, 0.5 (upright).
      tilt_range: tilt in rad that maps to a normalised reading of 1 (and
        ``-tilt_range`` to 0); readings are clipped to [0, 1].
      output_range: the outputs span [-output_range, output_range] rad.
      init_scale: standard deviation of the initial weights A and C; the
        biases start at 0, so the arms start within about ``init_scale`` rad
        of 0.
      learn_bias: also update b_j, b_k (as weights from a constant input 1).
      error_sign: per output (pitch, roll), the sign of the error ``d_k -
        x_k``; +1 when a positive output increases the tilt (the tilt frame
        above). -1 flips the direction of learning for that output.
      roll_joint_sign: the shoulder roll angle (both arms) is
        ``roll_joint_sign * O_1``; -1 moves both arms to the right (-y) for a
        positive O_1 with the +x roll axes of docs/conventions.md.
      outputs: what the two outputs drive (beyond the paper, whose learner
        moves the arms only): any of ``"arms"`` (the paper), ``"ankles"``
        (offsets on both ankle pitches from O_0 and ankle rolls from O_1),
        ``"hips"`` (hip pitch from O_0, hip roll from O_1), all at once.
      leg_gain: a leg offset is ``leg_gain * O_k`` rad (``O_k`` spans
        ``output_range``), signed so that a positive O_k leans the body in
        the direction of a positive tilt k, as for the arms (:func:`leg_offsets`).
    """

    hidden: int = 6
    learning_rate: float = 0.01
    desired: float = 0.5
    tilt_range: float = math.pi / 2
    output_range: float = math.pi / 2
    init_scale: float = 0.1
    learn_bias: bool = True
    error_sign: tuple[float, float] = (1.0, 1.0)
    roll_joint_sign: float = -1.0
    outputs: tuple[str, ...] = ("arms",)
    leg_gain: float = 0.1

    def __post_init__(self):
        if int(self.hidden) != self.hidden or self.hidden < 1:
            raise ConfigError(f"hidden must be a positive integer, got {self.hidden}")
        if not self.learning_rate >= 0:
            raise ConfigError(f"learning_rate must be >= 0, got {self.learning_rate}")
        if not 0.0 < self.desired < 1.0:
            raise ConfigError(f"desired must be in (0, 1), got {self.desired}")
        for name in ("tilt_range", "output_range"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.init_scale >= 0:
            raise ConfigError(f"init_scale must be >= 0, got {self.init_scale}")
        if len(self.error_sign) != N_OUTPUTS or any(
            s not in (1.0, -1.0) for s in self.error_sign
        ):
            raise ConfigError(f"error_sign must be two of +1/-1, got {self.error_sign}")
        if self.roll_joint_sign not in (1.0, -1.0):
            raise ConfigError(
                f"roll_joint_sign must be +1 or -1, got {self.roll_joint_sign}"
            )
        bad = [o for o in self.outputs if o not in OUTPUTS]
        if bad or not self.outputs or len(set(self.outputs)) != len(self.outputs):
            raise ConfigError(
                f"learner outputs must be distinct names from {', '.join(OUTPUTS)}, "
                f"got {','.join(self.outputs) or 'none'}"
            )
        if not (math.isfinite(self.leg_gain) and self.leg_gain >= 0):
            raise ConfigError(f"leg_gain must be finite and >= 0, got {self.leg_gain}")

    @property
    def legs(self) -> bool:
        return any(o in ("ankles", "hips") for o in self.outputs)

    def replace(self, **changes) -> BalanceConfig:
        return dataclasses.replace(self, **changes)


def default_config() -> BalanceConfig:
    """The settings used for the paper's 3-D experiment (Section V.B)."""
    return BalanceConfig()


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["A", "b_hidden", "C", "b_out"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class BalanceParams:
    """The network weights.

    Attributes:
      A: [m, p] input-to-hidden weights (the paper's A_ij).
      b_hidden: [p] hidden biases b_j.
      C: [p, q] hidden-to-output weights C_jk.
      b_out: [q] output biases b_k.
    """

    A: jax.Array
    b_hidden: jax.Array
    C: jax.Array
    b_out: jax.Array

    def replace(self, **changes) -> BalanceParams:
        return dataclasses.replace(self, **changes)


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["params", "opt_state", "step"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class TrainState:
    """The learner: weights, optax state (holds eta) and update count.

    It lives outside the robot's state, so it keeps learning across falls and
    resets of the robot.
    """

    params: BalanceParams
    opt_state: optax.OptState
    step: jax.Array

    def replace(self, **changes) -> TrainState:
        return dataclasses.replace(self, **changes)


def optimizer(learning_rate: float | jax.Array) -> optax.GradientTransformation:
    """SGD whose learning rate sits in the state (``hyperparams``)."""
    return optax.inject_hyperparams(optax.sgd)(learning_rate=learning_rate)


def learning_rate(state: TrainState) -> jax.Array:
    """The eta a state learns with (shape [] or the vmapped batch shape)."""
    return state.opt_state.hyperparams["learning_rate"]


def init(
    key: jax.Array,
    config: BalanceConfig,
    learning_rate: float | jax.Array | None = None,
) -> TrainState:
    """A fresh learner: weights ~ N(0, init_scale^2), zero biases.

    Args:
      key: PRNG key.
      config: static settings.
      learning_rate: eta; ``config.learning_rate`` if None. May be a traced
        scalar, so ``jax.vmap(init, (0, None, 0))`` learns several rates.
    """
    eta = config.learning_rate if learning_rate is None else learning_rate
    key_a, key_c = jax.random.split(key)
    p = config.hidden
    params = BalanceParams(
        A=config.init_scale * jax.random.normal(key_a, (N_INPUTS, p)),
        b_hidden=jnp.zeros((p,)),
        C=config.init_scale * jax.random.normal(key_c, (p, N_OUTPUTS)),
        b_out=jnp.zeros((N_OUTPUTS,)),
    )
    opt_state = optimizer(jnp.asarray(eta, jnp.float32)).init(params)
    return TrainState(params=params, opt_state=opt_state, step=jnp.zeros((), jnp.int32))


def normalise_tilt(tilt: jax.Array, config: BalanceConfig) -> jax.Array:
    """Tilt [..., 2] (pitch, roll) in rad to the sensor reading in [0, 1]."""
    return jnp.clip(0.5 + tilt / (2.0 * config.tilt_range), 0.0, 1.0)


def forward(params: BalanceParams, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eqs. (15)-(16) up to the output sigmoid.

    Args:
      params: weights.
      x: [2] normalised tilt reading.

    Returns:
      ``(hidden, u)``: the hidden activations S [p] and the normalised outputs
      u = sigma(O'_k) [2] in (0, 1).
    """
    hidden = jax.nn.sigmoid(x @ params.A + params.b_hidden)
    u = jax.nn.sigmoid(hidden @ params.C + params.b_out)
    return hidden, u


def outputs(params: BalanceParams, tilt: jax.Array, config: BalanceConfig) -> jax.Array:
    """The network outputs O_k [2] in rad (tilt frame: pitch, roll)."""
    _, u = forward(params, normalise_tilt(tilt, config))
    return config.output_range * (2.0 * u - 1.0)


def arm_targets(out: jax.Array, config: BalanceConfig) -> jax.Array:
    """Network outputs O [2] to shoulder targets [4] in rad.

    Order: l_shoulder_pitch, l_shoulder_roll, r_shoulder_pitch,
    r_shoulder_roll. Both arms move together (see the module docstring).
    """
    pitch = out[0]
    roll = config.roll_joint_sign * out[1]
    return jnp.stack([pitch, roll, pitch, roll])


# Leg joints (per leg, gait.LEG_JOINT_NAMES order) each output drives, and
# the sign that makes a positive output lean the body toward a positive tilt.
# With the foot (or, for the hips, the legs) held, a joint turning by +d about
# its axis a turns the body by -d about a; the tilt axes are +y (pitch) and
# +x (roll), the pitch joints turn about -y, the roll joints about +x
# (docs/conventions.md): pitch joints get +O_0, roll joints -O_1.
_LEG_REACH = {
    "ankles": ((4, 0, 1.0), (5, 1, -1.0)),
    "hips": ((2, 0, 1.0), (1, 1, -1.0)),
}


def leg_offsets(out: jax.Array, config: BalanceConfig) -> jax.Array:
    """Network outputs O [2] to leg offsets [12] in rad (both legs alike),
    for the ``outputs`` the config names (zeros for the arms alone)."""
    per_leg = jnp.zeros(6, jnp.float32)
    for name in config.outputs:
        for joint, k, sign in _LEG_REACH.get(name, ()):
            per_leg = per_leg.at[joint].add(sign * config.leg_gain * out[k])
    return jnp.concatenate([per_leg, per_leg])


def policy(params: BalanceParams, tilt: jax.Array, config: BalanceConfig) -> jax.Array:
    """Tilt [2] (pitch, roll) in rad to shoulder targets [4] in rad, and with
    leg outputs also the leg offsets: then ``[16]`` (arms, then 12 legs)."""
    out = outputs(params, tilt, config)
    arms = arm_targets(out, config)
    if "arms" not in config.outputs:
        arms = jnp.zeros_like(arms)
    if not config.legs:
        return arms
    return jnp.concatenate([arms, leg_offsets(out, config)])


def error(tilt: jax.Array, config: BalanceConfig) -> jax.Array:
    """The output error e_k = error_sign_k (d_k - x_k) of Eq. (17), [2]."""
    sign = jnp.asarray(config.error_sign)
    return sign * (config.desired - normalise_tilt(tilt, config))


def surrogate_loss(
    params: BalanceParams, tilt: jax.Array, config: BalanceConfig
) -> jax.Array:
    """A loss whose gradient is minus the increments of Eqs. (17)-(20).

    ``L = -sum_k sg(e_k) sigma(O'_k)``: dL/dO'_k = -e_k sigma'(O'_k) =
    -delta_k, and the chain rule gives -S_j delta_k for C_jk and -x_i delta_j
    for A_ij, with delta_j of Eq. (18).
    """
    x = normalise_tilt(tilt, config)
    _, u = forward(params, x)
    e = jax.lax.stop_gradient(error(tilt, config))
    return -jnp.sum(e * u)


def update(state: TrainState, tilt: jax.Array, config: BalanceConfig) -> TrainState:
    """One online learning step from the measured tilt [2] (rad).

    Pure and jit/vmap/scan-safe. The forward pass uses the current tilt as the
    input and the current weights for delta_j (Eq. 18 with C(t)).
    """
    grads = jax.grad(surrogate_loss)(state.params, tilt, config)
    if not config.learn_bias:
        grads = grads.replace(
            b_hidden=jnp.zeros_like(grads.b_hidden), b_out=jnp.zeros_like(grads.b_out)
        )
    # The learning rate is read from opt_state; the constructor's value is unused.
    tx = optimizer(config.learning_rate)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return TrainState(params=params, opt_state=opt_state, step=state.step + 1)


def act(
    state: TrainState, tilt: jax.Array, config: BalanceConfig, learn: bool = True
) -> tuple[TrainState, jax.Array]:
    """Learn from the tilt (if ``learn``), then return the arm targets [4].

    The order used in the rollouts: observe tilt(t), update the weights with
    the error of tilt(t), command the arms for the next control cycle.
    """
    if learn:
        state = update(state, tilt, config)
    return state, policy(state.params, tilt, config)


# -- the online rollout -------------------------------------------------------


def learner_policy(env, config: BalanceConfig):
    """A ``policy_fn(carry, state) -> (carry, arm_action[4])`` for the humanoid.

    The carry is the :class:`TrainState`. Each control cycle reads the trunk
    IMU's current tilt (``env.sensors``, after any fall reset), learns from it
    (:func:`update`, a no-op when eta = 0) and commands the arms
    (:func:`policy`). Use with ``cpgevo.body.humanoid.rollout`` / ``make_rollout``:
    the learner step and the physics step share one jitted ``lax.scan``.
    """

    def policy_fn(carry: TrainState, state):
        tilt, _ = env.sensors(state.data)
        return act(carry, tilt, config, learn=True)

    return policy_fn


def init_batch(
    key: jax.Array,
    config: BalanceConfig,
    learning_rates: jax.Array,
    n_networks: int | None = None,
) -> TrainState:
    """One learner per entry of ``learning_rates`` [B].

    ``n_networks``: learner b starts from initial network ``b % n_networks``
    (so conditions that differ only in eta start from the same weights);
    ``None`` gives every learner its own key.
    """
    n = learning_rates.shape[0]
    keys = jax.random.split(key, n if n_networks is None else n_networks)
    keys = keys[jnp.arange(n) % keys.shape[0]]
    return jax.vmap(lambda k, eta: init(k, config, eta))(keys, learning_rates)
