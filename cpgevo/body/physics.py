"""A run's ``[physics]`` section: which robot a run evolves on, the planar
walker (the paper) or the 3-D humanoid (``cpgevo.body.fitness3d``, beyond the
paper), and which engine walks the 3-D one.

``kind`` names the robot (``"planar"`` or ``"3d"``), ``impl`` the engine of a
3-D run (``"c"``, MuJoCo C; ``"mjx"``, MJX; ``"auto"``). The old spellings
(``kind = "mjx"``, ``impl = "jax"``, of config.json files written before the
names said the choice) are read as the new ones (:data:`KIND_ALIASES`,
:data:`IMPL_ALIASES`).

Kept apart from ``fitness3d`` so that reading a config does not load MuJoCo
or MJX. The 3-D fitness has the planar fitness's six terms, measured on the
3-D body, and three more (:data:`EXTRA_TERMS`): the mean time to the first
fall (s), the mean forward speed up to it (m/s) and the fraction of the K
starts that stay up for the whole horizon.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cpgevo.cpg import command
from cpgevo.cpg.oscillator import CONTROL_PERIOD_S
from cpgevo.errors import ConfigError
from cpgevo.measure import terms as fterms

DT = CONTROL_PERIOD_S
KINDS = ("planar", "3d")
IMPLS = ("auto", "c", "mjx")
# Old names, still read: a config.json of an older run resumes with them.
KIND_ALIASES = {"mjx": "3d"}
IMPL_ALIASES = {"jax": "mjx"}
AGGREGATES = ("mean", "worst")
EXTRA_TERMS = ("survival_s", "forward_speed", "upright_fraction")
TERM_NAMES = fterms.TERM_NAMES + EXTRA_TERMS
N_TERMS = len(TERM_NAMES)
# A steering run's two more terms (``commands = true``): the mean absolute
# speed (m/s) and yaw-rate (rad/s) errors over its walks' command segments.
COMMAND_TERMS = ("command_speed_error", "command_turn_error")
# Where a training push comes from (``push_directions``).
PUSH_DIRECTIONS = ("any", "sides")
# The [physics] keys that disturb the 3-D walks (0 each: none).
DISTURBANCES = ("push_impulse", "mass_range", "friction_range", "stiffness_range",
                "latency", "slope", "imu_noise")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """A run's ``[physics]`` section (frozen, hashable, JSON-able).

    Attributes:
        kind: the robot: ``"planar"`` (the paper: the kinematic walker of
            ``fitness``) or ``"3d"`` (the 3-D humanoid, this module); the old
            ``"mjx"`` is read as ``"3d"``.
        impl: the engine of a 3-D run: ``"c"`` (MuJoCo C, float64, via a host
            call), ``"mjx"`` (MJX, float32) or ``"auto"`` (C on CPU, MJX
            otherwise); the old ``"jax"`` is read as ``"mjx"``.
        seconds: horizon S of a 3-D walk (a positive multiple of 0.01 s,
            longer than ``fitness.warmup_steps``).
        starts: K, starts per genome (start 0 is the standing start, the
            others perturbed).
        joint_noise: standard deviation (rad) of the Gaussian noise on every
            joint angle of a perturbed start.
        push: standard deviation (m/s) of the trunk's horizontal velocity at
            a perturbed start (a push), 0 for none.
        aggregate: the genome's fitness over its K starts, ``"mean"`` or
            ``"worst"``.
        fall_weight, progress_weight: weights of the survival and the forward
            progress terms (module docstring).
        feedback: sensory feedback into the oscillator during the 3-D walks
            (``cpgevo.body.feedback`` spec, e.g. ``"roll:hip_roll:evolve"``;
            ``"none"``, the paper, by default). A gain ``evolve`` is a gene:
            the genome grows by one gene per such term, after the 53
            (``cpgevo.closedloop``). 3-D only: the planar walker has no
            dynamics, its feedback signals are zero.
        feedback_gain_max: upper bound of an evolved gain (the lower is 0).
        push_impulse: disturbances during the walks (beyond the paper, 3-D
            only; all 0 by default: none): each perturbed start
            (1..K-1) draws its own (``fitness3d.disturbances``). This one: a
            push on the trunk of impulse uniform in [0, push_impulse] N*s over
            0.1 s, in a uniform horizontal direction.
        push_window: ``[earliest, latest]`` s: when that push begins (uniform).
        push_directions: where that push comes from: ``"any"`` (the default,
            a uniform direction) or ``"sides"`` (uniform within 45 degrees of
            the robot's left or right, each side half the time: the lateral
            half of the circle, where the check's side pushes are, leaving
            out the front and back pushes of more than 1 N*s that no gait
            evolved here survives; docs/results.md, "Gaits that keep walking").
        mass_range: the trunk's mass times a uniform draw in [1 - r, 1 + r].
        friction_range: friction 1.0 times a uniform draw in [1 - r, 1 + r].
        stiffness_range: servo stiffness times a uniform draw in [1 - r, 1 + r].
        latency: control latency, a uniform integer 0..latency cycles.
        slope: floor slope (rad), uniform in [-slope, slope] (> 0 uphill).
        imu_noise: standard deviation of the noise on the tilt (rad) and gyro
            (rad/s) read by the feedback (closed loop only).
        redraw_every: R, generations per block of fresh draws (beyond the
            paper; 0, the default, keeps one draw of the K starts and their
            disturbances for the whole run). With R > 0, block ``b``
            (generations ``b R .. b R + R - 1``) walks every genome on draw
            ``b`` (``fitness3d.starts`` / ``disturbances``; draw 0 is the
            fixed run's), and the whole population is walked again on it
            when the block begins, so the steady-state GA compares genomes on
            the same draw (common random numbers within a block) and no
            genome keeps a score earned on starts the others no longer face
            (docs/evolution.md, "Fresh draws").
        hall_of_fame: H, genomes kept with their scores summed over every
            draw they were walked on (beyond the paper; 0, the default, off;
            needs ``redraw_every``). At each block's start the H of them and
            the population's H best of the block that ended are walked on
            the new draw, and the H best means stay; after the last
            generation they are walked on one more draw, never used in the
            run, and best.json is the best mean, not the best on the last
            draw alone. The search itself is unchanged (docs/evolution.md,
            "Hall of fame").
        commands: steering (beyond the paper, 3-D only; ``cpgevo.body.steer``):
            each walk follows a schedule of speed and yaw-rate commands, four
            command gains (``cpgevo.cpg.command``) are genes after the 53 and
            any evolved feedback gains, and the fitness scores the tracking
            in place of the progress term.
        speed_range, turn_range: ``[low, high]`` of the drawn speed (m/s) and
            yaw-rate (rad/s) commands.
        command_segments: segments of a walk, each with its own command (the
            first is the neutral command, ``command_v_ref`` and no turn).
        command_settle: s at each segment's start not scored (the gait
            settles on its new command).
        command_v_ref: the neutral speed command (m/s; 0.1, the paper's d_v,
            by default): at it every command factor is 1, so the gait walks
            as it was seeded; a gait evolved at another d_v steers about its
            own (inside ``speed_range``).
        command_yaw_min: the search's lower bound of the hip yaw gain (per
            rad/s; 0 by default: a positive turn command yaws the leg flexed
            forward to the left). Down to ``-6``: the gain's sign is evolved,
            for a gait that the positive gain turns the wrong way
            (``cpgevo.cpg.command``).
        command_weight: weight of the tracking error (each of speed and yaw
            rate normalised by ``steer.SPEED_TOL``, ``steer.TURN_TOL`` and
            capped at ``steer.ERROR_CAP``; a segment the robot falls in
            scores the cap).
    """

    kind: str = "planar"
    impl: str = "auto"
    seconds: float = 8.0
    starts: int = 8
    joint_noise: float = 0.02
    push: float = 0.0
    aggregate: str = "mean"
    fall_weight: float = 1.0
    progress_weight: float = 0.2
    feedback: str = "none"
    feedback_gain_max: float = 2.0
    push_impulse: float = 0.0
    push_window: tuple[float, ...] = (1.0, 6.0)
    push_directions: str = "any"
    mass_range: float = 0.0
    friction_range: float = 0.0
    stiffness_range: float = 0.0
    latency: int = 0
    slope: float = 0.0
    imu_noise: float = 0.0
    redraw_every: int = 0
    hall_of_fame: int = 0
    commands: bool = False
    speed_range: tuple[float, ...] = (0.05, 0.2)
    turn_range: tuple[float, ...] = (-0.3, 0.3)
    command_segments: int = 4
    command_settle: float = 1.0
    command_weight: float = 1.0
    command_v_ref: float = 0.1
    command_yaw_min: float = 0.0

    def __post_init__(self):
        for name, aliases in (("kind", KIND_ALIASES), ("impl", IMPL_ALIASES)):
            value = getattr(self, name)
            if isinstance(value, str) and value in aliases:
                object.__setattr__(self, name, aliases[value])
        for name, valid in (("kind", KINDS), ("impl", IMPLS),
                            ("aggregate", AGGREGATES)):  # fmt: skip
            value = getattr(self, name)
            if value not in valid:
                raise ConfigError(
                    f"physics.{name} must be one of {', '.join(valid)}, got {value!r}"
                )
        if not isinstance(self.starts, int) or isinstance(self.starts, bool):
            raise ConfigError(f"physics.starts must be an integer, got {self.starts!r}")
        if self.starts < 1:
            raise ConfigError(f"physics.starts must be at least 1, got {self.starts}")
        # A finite horizon can still overflow in steps (1.8e306 s / 0.01 s).
        steps = self.seconds / DT if np.isfinite(self.seconds) else 0.0
        steps = steps if np.isfinite(steps) else 0.0
        if not (self.seconds > 0 and steps and abs(steps - round(steps)) < 1e-6):
            raise ConfigError(
                "physics.seconds must be a positive multiple of the 0.01 s control "
                f"period, got {self.seconds}"
            )
        for name in ("joint_noise", "push", "fall_weight", "progress_weight"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(
                    f"physics.{name} must be finite and >= 0, got {value}"
                )
        if not isinstance(self.feedback, str):
            raise ConfigError(
                f"physics.feedback must be a string, got {self.feedback!r}"
            )
        fb = self.feedback_config  # validates the spec
        if fb.terms and not self.three_d:
            raise ConfigError(
                'physics.feedback needs kind = "3d": the planar walker has no '
                "dynamics (its trunk never tilts), so its feedback signals are zero"
            )
        g = self.feedback_gain_max
        if not (np.isfinite(g) and g > 0):
            raise ConfigError(
                f"physics.feedback_gain_max must be finite and > 0, got {g}"
            )
        self._check_disturbances()
        self._check_commands()
        r = self.redraw_every
        if not isinstance(r, int) or isinstance(r, bool) or r < 0:
            raise ConfigError(
                f"physics.redraw_every must be an integer >= 0 (generations), got {r!r}"
            )
        if r and not self.three_d:
            raise ConfigError('physics.redraw_every needs kind = "3d"')
        if r and self.starts < 2:
            raise ConfigError(
                "physics.redraw_every needs starts >= 2: start 0 is the standing "
                "start, the same in every draw"
            )
        h = self.hall_of_fame
        if not isinstance(h, int) or isinstance(h, bool) or not 0 <= h <= 256:
            raise ConfigError(
                f"physics.hall_of_fame must be an integer 0..256 (genomes), got {h!r}"
            )
        if h and not r:
            raise ConfigError(
                "physics.hall_of_fame needs redraw_every > 0: with one draw every "
                "genome keeps its one score"
            )

    def _check_disturbances(self):
        limits = {"push_impulse": 20.0, "mass_range": 0.9, "friction_range": 0.9,
                  "stiffness_range": 0.9, "slope": 0.3, "imu_noise": 1.0}  # fmt: skip
        for name, top in limits.items():
            v = getattr(self, name)
            if not (np.isfinite(v) and 0 <= v <= top):
                raise ConfigError(f"physics.{name} must be in [0, {top:g}], got {v}")
        lat = self.latency
        if not isinstance(lat, int) or isinstance(lat, bool) or not 0 <= lat <= 5:
            raise ConfigError(f"physics.latency must be 0..5 cycles, got {lat!r}")
        w = tuple(self.push_window)
        ok = len(w) == 2 and all(np.isfinite(x) for x in w) and 0 <= w[0] <= w[1]
        # 1e-9: a push that ends with the walk (0.2 + 0.1 > 0.3 in floats)
        if not ok or (self.push_impulse > 0 and w[1] + 0.1 > self.seconds + 1e-9):
            raise ConfigError(
                "physics.push_window must be [earliest, latest] s with "
                f"0 <= earliest <= latest <= seconds - 0.1, got {list(w)}"
            )
        if self.push_directions not in PUSH_DIRECTIONS:
            raise ConfigError(
                f"physics.push_directions must be one of {', '.join(PUSH_DIRECTIONS)}, "
                f"got {self.push_directions!r}"
            )
        if self.disturbed and not self.three_d:
            raise ConfigError(
                'physics disturbances (push_impulse, ...) need kind = "3d"'
            )

    def _check_commands(self):
        if not isinstance(self.commands, bool):
            raise ConfigError(
                f"physics.commands must be true or false, got {self.commands!r}"
            )
        for name, top in (("speed_range", 1.0), ("turn_range", 2.0)):
            r = tuple(getattr(self, name))
            low = 0.0 if name == "speed_range" else -top
            ok = len(r) == 2 and all(np.isfinite(x) for x in r)
            if not (ok and low <= r[0] <= r[1] <= top):
                raise ConfigError(
                    f"physics.{name} must be [low, high] with {low:g} <= low <= high "
                    f"<= {top:g}, got {list(r)}"
                )
        n = self.command_segments
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ConfigError(
                f"physics.command_segments must be an integer >= 1, got {n!r}"
            )
        w = self.command_weight
        if not (np.isfinite(w) and w >= 0):
            raise ConfigError(
                f"physics.command_weight must be finite and >= 0, got {w}"
            )
        v_ref = self.command_v_ref
        if not (_finite_number(v_ref) and 0 < v_ref <= 1):
            raise ConfigError(
                f"physics.command_v_ref must be a speed in (0, 1] m/s, got {v_ref!r}"
            )
        y_min, floor = self.command_yaw_min, command.GAIN_MIN[3]
        if not (_finite_number(y_min) and floor <= y_min <= 0):
            raise ConfigError(
                f"physics.command_yaw_min must be in [{floor:g}, 0] (per rad/s), "
                f"got {y_min!r}"
            )
        lo, hi = self.speed_range
        if self.commands and not lo - 1e-9 <= v_ref <= hi + 1e-9:
            raise ConfigError(
                f"physics.command_v_ref ({v_ref:g} m/s) must lie in speed_range "
                f"{list(self.speed_range)}: it is segment 0's command"
            )
        settle = self.command_settle
        if not (np.isfinite(settle) and settle >= 0):
            raise ConfigError(f"physics.command_settle must be >= 0 s, got {settle}")
        seg = self.seconds / n
        if self.commands and seg - settle < 0.5 - 1e-9:
            raise ConfigError(
                f"physics.command_settle must leave >= 0.5 s of each {seg:g} s command "
                f"segment scored (seconds / command_segments), got {settle}"
            )
        if self.commands and not self.three_d:
            raise ConfigError('physics.commands needs kind = "3d"')

    @property
    def disturbed(self) -> bool:
        """Any disturbance during the walks (``push_impulse``, ...)."""
        return any(getattr(self, n) for n in DISTURBANCES)

    @property
    def n_steps(self) -> int:
        return round(self.seconds / DT)

    @property
    def three_d(self) -> bool:
        return self.kind == "3d"

    @property
    def feedback_config(self):
        """The parsed ``feedback`` (a ``cpgevo.body.feedback.FeedbackConfig``)."""
        from cpgevo.body import feedback

        return feedback.parse(self.feedback, evolve=True)

    @property
    def n_feedback_genes(self) -> int:
        """Genes after the 53: one per evolved feedback gain."""
        return len(self.feedback_config.evolved)

    @property
    def n_command_genes(self) -> int:
        """Genes after the feedback gains: the command gains of a steering run."""
        from cpgevo.cpg import command

        return command.N_GENES if self.commands else 0


def _finite_number(x) -> bool:
    """``x`` is a finite int or float (not a bool, not a string)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)


def term_names(physics: PhysicsConfig | None) -> tuple[str, ...]:
    """The names of a run's fitness terms (6 planar, 9 in 3-D)."""
    if physics is None or not physics.three_d:
        return fterms.TERM_NAMES
    return TERM_NAMES + (COMMAND_TERMS if physics.commands else ())


def resolve_impl(impl: str) -> str:
    """The engine that runs: ``"auto"`` -> ``"c"`` on a CPU backend, ``"mjx"``
    otherwise (an old ``"jax"`` is ``"mjx"``)."""
    if impl == "auto":
        import jax

        return "c" if jax.default_backend() == "cpu" else "mjx"
    return IMPL_ALIASES.get(impl, impl)
