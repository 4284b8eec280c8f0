"""Property tests of issue #7 (hypothesis): configs and hostile genomes.

- Any config dict with one bad entry (an unknown key, a value of the wrong type,
  a value out of range, a non-finite number, a number too big for int32 or
  float32) raises ``ConfigError`` naming the
  field, and never any other exception.
- Any valid config round-trips through TOML (``to_toml`` / ``load``) and through
  ``config.json`` (``to_dict`` / ``from_dict``).
- Populations salted with hostile genomes (NaN, inf, huge, out of bounds) go
  through a few SSGA generations with the real fitness: never a NaN fitness, and
  a non-finite genome never becomes the best.
"""

import math
import string

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cpgevo.cpg import gait, genome, oscillator
from cpgevo.errors import ConfigError
from cpgevo.evolve import config, ssga
from cpgevo.planar import fitness

N_TERMS = fitness.N_TERMS
assert N_TERMS == config.N_TERMS == 6

BASE = config.to_dict(config.preset("quick"))
SECTIONS = {k: v for k, v in BASE.items() if isinstance(v, dict)}
FIELDS = [(s, k) for s, keys in SECTIONS.items() for k in keys]

# --- bad configs -------------------------------------------------------------


def wrong_type_values(default):
    """Values of a type other than the field's (ints are fine for floats)."""
    text = st.text(max_size=5)
    lists = st.lists(st.integers(0, 3), max_size=3)
    if isinstance(default, bool):
        return st.one_of(st.integers(), st.floats(), text, lists)
    if isinstance(default, int):
        non_integral = st.floats().filter(lambda x: not x.is_integer())
        return st.one_of(st.booleans(), non_integral, st.just(3.0), text, lists)
    if isinstance(default, float):
        return st.one_of(st.booleans(), text, lists, st.none())
    if isinstance(default, str):
        return st.one_of(st.integers(), st.floats(), st.booleans(), lists)
    if isinstance(default, list):
        return st.one_of(st.integers(), st.floats(), text, st.booleans())
    raise AssertionError(default)


def non_finite(default):
    bad = st.sampled_from([math.nan, math.inf, -math.inf])
    if isinstance(default, list):
        return st.tuples(bad, st.integers(0, len(default) - 1)).map(
            lambda t: [t[0] if i == t[1] else v for i, v in enumerate(default)]
        )
    return bad


def huge(default):
    """Beyond int32 / float32: finite in Python, overflow in JAX."""
    if isinstance(default, int):
        return st.integers(min_value=2**31) | st.integers(max_value=-(2**31))
    big = st.floats(min_value=3.5e38, allow_infinity=False)
    big = big | big.map(lambda x: -x)
    if isinstance(default, list):
        return big.map(lambda x: [x, *default[1:]])
    return big


# (section, key) -> values out of range, and the field the message must name.
OUT_OF_RANGE = {
    ("evolution", "population"): (st.integers(max_value=1), "evolution.population"),
    ("evolution", "generations"): (st.integers(max_value=0), "evolution.generations"),
    ("evolution", "children"): (
        st.one_of(st.integers(max_value=0), st.integers(min_value=5000)),
        "evolution.children",
    ),
    ("evolution", "alpha"): (st.floats(max_value=-1e-9), "evolution.alpha"),
    ("evolution", "beta"): (st.floats(max_value=-1e-9), "evolution.beta"),
    ("evolution", "r_max"): (
        st.one_of(st.floats(max_value=-1e-9), st.floats(min_value=1.0001)),
        "evolution.r_max",
    ),
    ("evolution", "seed"): (
        st.one_of(st.integers(max_value=-1), st.integers(min_value=2**32)),
        "evolution.seed",
    ),
    ("run", "chunk"): (st.integers(max_value=0), "run.chunk"),
    ("run", "checkpoint_every"): (
        # Not a multiple of any preset's chunk (1000, 500, 50, 5).
        st.integers().filter(lambda v: v < 1 or v % 5),
        "run.checkpoint_every",
    ),
    ("run", "keep_checkpoints"): (st.integers(max_value=0), "run.keep_checkpoints"),
    ("run", "log_every"): (st.integers(max_value=0), "run.log_every"),
    ("bounds", "weight_min"): (st.floats(min_value=3.5), "bounds.weight_min"),
    ("bounds", "gain_max"): (st.floats(max_value=0.8), "bounds.gain_max"),
    ("fitness_params", "weights"): (
        st.lists(st.floats(-1, 1), max_size=8).filter(lambda w: len(w) != N_TERMS),
        "fitness_params.weights",
    ),
    ("fitness_params", "desired_speed"): (
        st.floats(max_value=-1e-9),
        "fitness_params.desired_speed",
    ),
    ("fitness_params", "step_height_cap"): (
        st.floats(max_value=-1e-9),
        "fitness_params.step_height_cap",
    ),
    ("fitness", "n_steps"): (st.integers(max_value=0), "fitness.n_steps"),
    ("fitness", "warmup_steps"): (st.integers(max_value=-1), "fitness.warmup_steps"),
    ("fitness", "speed_filter_s"): (
        st.floats(max_value=-1e-9),
        "fitness.speed_filter_s",
    ),
    ("fitness", "reading"): (
        st.text(max_size=12).filter(lambda r: r not in gait.READINGS),
        "fitness.reading",
    ),
    ("fitness", "foot_clearance"): (
        st.floats(max_value=-1e-9),
        "fitness.foot_clearance",
    ),
    ("fitness", "zmp_filter_hz"): (
        st.one_of(st.floats(max_value=0), st.floats(min_value=1 / (np.pi * 0.01))),
        "fitness.zmp_filter_hz",
    ),
    ("fitness", "double_support_height"): (
        st.floats(max_value=-1e-9),
        "fitness.double_support_height",
    ),
    ("oscillator", "tau_inner"): (st.floats(max_value=0), "oscillator.tau_inner"),
    ("oscillator", "dt"): (st.floats(max_value=0), "oscillator.dt"),
    ("oscillator", "b"): (st.floats(max_value=-1e-9), "oscillator.b"),
    ("oscillator", "n_substeps"): (st.integers(max_value=0), "oscillator.n_substeps"),
    ("oscillator", "method"): (
        st.text(max_size=6).filter(lambda m: m not in oscillator.METHODS),
        "oscillator.method",
    ),
}
KEYCHARS = string.ascii_lowercase + "_"


@st.composite
def bad_config(draw):
    """``(data, field)``: a config dict with one bad entry and the field (dotted)
    its error must name."""
    kind = draw(
        st.sampled_from(["unknown", "typo", "type", "range", "non-finite", "huge"])
    )
    section, key = draw(st.sampled_from(FIELDS))
    default = SECTIONS[section][key]
    data = {"preset": draw(st.sampled_from(config.PRESETS))}
    if kind == "unknown":
        name = draw(st.text(KEYCHARS, min_size=1, max_size=12))
        if draw(st.booleans()):  # a top-level key
            valid = {"preset", "sweep", *SECTIONS}
            name = draw(
                st.text(KEYCHARS, min_size=1, max_size=12).filter(
                    lambda n: n not in valid
                )
            )
            data[name] = {}
            return data, name
        name = name if name not in SECTIONS[section] else name + "_x"
        data[section] = {name: default}
        return data, f"{section}.{name}"
    if kind == "typo":  # one character dropped: the closest key is suggested
        i = draw(st.integers(0, len(key) - 1))
        name = key[:i] + key[i + 1 :]
        if name in SECTIONS[section] or len(key) < 4:
            name = key + "s_"
        data[section] = {name: default}
        return data, f"{section}.{name}"
    numeric = isinstance(default, float | list) and not isinstance(default, bool)
    if kind == "non-finite" and numeric:
        value = draw(non_finite(default))
    elif kind == "huge" and (numeric or type(default) is int):
        value = draw(huge(default))
        if (section, key) == ("evolution", "seed") and 0 <= value < 2**32:
            value += 2**32  # seeds are valid up to 2**32 - 1 (a uint32 key)
    elif kind == "type":
        value = draw(wrong_type_values(default))
    else:
        (section, key), (values, field) = draw(
            st.sampled_from(list(OUT_OF_RANGE.items()))
        )
        data[section] = {key: draw(values)}
        return data, field
    data[section] = {key: value}
    return data, f"{section}.{key}"


@settings(max_examples=300, deadline=None)
@given(bad_config())
def test_bad_config_raises_config_error_naming_the_field(case):
    data, field = case
    with pytest.raises(ConfigError) as err:  # and nothing else
        config.from_dict(data)
    assert isinstance(err.value, ValueError)
    message = str(err.value)
    assert field in message, (data, message)
    assert "\n" not in message
    if "unknown key" in message and "(did you mean" in message:
        suggested = message.split("(did you mean '")[1].split("'")[0]
        assert suggested in {
            "preset",
            "sweep",
            *SECTIONS,
            *sum((list(v) for v in SECTIONS.values()), []),
        }


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(FIELDS), st.data())
def test_typo_of_a_key_suggests_it(field, data):
    section, key = field
    if len(key) < 5:
        return
    i = data.draw(st.integers(1, len(key) - 1))
    typo = key[:i] + key[i + 1 :]  # one character dropped
    if typo in SECTIONS[section]:
        return
    with pytest.raises(ConfigError, match=f"did you mean '{key}'"):
        config.from_dict({section: {typo: SECTIONS[section][key]}})


# --- valid configs round-trip ---------------------------------------------------

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
non_negative = st.floats(0, 1e3, allow_nan=False, allow_infinity=False)
positive = st.floats(1e-6, 1e3, allow_nan=False, allow_infinity=False)


@st.composite
def valid_config(draw):
    preset = draw(st.sampled_from(config.PRESETS))
    physics = config.preset(preset).physics
    # A 3-D preset's walk must outlast the warm-up (config checks it).
    three_d = physics is not None and physics.three_d
    warmup_max = physics.n_steps - 1 if three_d else 10**3
    # An evolution strategy (cma3d) asks for >= 2 candidates a generation.
    least = 1 if config.preset(preset).evolution.strategy == "ssga" else 2
    population = draw(st.integers(least + 1, 10**6))
    chunk = draw(st.integers(1, 1000))
    w_low, w_high = sorted(draw(st.lists(finite, min_size=2, max_size=2, unique=True)))
    g_low, g_high = sorted(draw(st.lists(finite, min_size=2, max_size=2, unique=True)))
    sections = {
        "evolution": {
            "population": population,
            "generations": draw(st.integers(1, 10**7)),
            "children": draw(st.integers(least, population - 1)),
            "alpha": draw(non_negative),
            "beta": draw(non_negative),
            "r_max": draw(st.floats(0, 1)),
            "seed": draw(st.integers(0, 2**32 - 1)),
        },
        "run": {
            "chunk": chunk,
            "checkpoint_every": chunk * draw(st.integers(1, 100)),
            "keep_checkpoints": draw(st.integers(1, 20)),
            "log_every": draw(st.integers(1, 10**4)),
            "figures": draw(st.booleans()),
        },
        "bounds": {
            "weight_min": w_low,
            "weight_max": w_high,
            "gain_min": g_low,
            "gain_max": g_high,
        },
        "fitness": {
            "n_steps": draw(st.integers(1, 10**4)),
            "warmup_steps": draw(st.integers(0, min(10**3, warmup_max))),
            "speed_filter_s": draw(non_negative),
            "reading": draw(st.sampled_from(sorted(gait.READINGS))),
            "foot_clearance": draw(st.floats(0, 0.02)),
            "zmp_filter_hz": draw(st.floats(0.1, 30)),
            "double_support_height": draw(st.floats(0, 0.05)),
        },
        "fitness_params": {
            "weights": draw(
                st.lists(
                    finite | st.integers(-5, 5), min_size=N_TERMS, max_size=N_TERMS
                )
            ),
            "desired_speed": draw(non_negative),
            "desired_step_length": draw(non_negative),
            "step_height_cap": draw(non_negative),
        },
        "oscillator": {
            "tau_inner": draw(positive),
            "tau_adapt": draw(positive),
            "b": draw(non_negative),
            "tonic": draw(finite),
            "dt": draw(positive),
            "n_substeps": draw(st.integers(1, 20)),
            "method": draw(st.sampled_from(oscillator.METHODS)),
        },
    }
    # Any subset of sections and keys: the rest comes from the preset.
    data = {"preset": preset}
    for name, values in sections.items():
        if draw(st.booleans()) or name in ("evolution", "run"):
            data[name] = values
    return data


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_config())
def test_valid_config_round_trips(tmp_path_factory, data):
    cfg = config.from_dict(data)
    for section, values in data.items():
        if section == "preset":
            assert cfg.preset == values
            continue
        for key, value in values.items():
            stored = config.to_dict(cfg)[section][key]
            assert (
                stored == value
                and type(stored) is type(value)
                or (isinstance(value, list) and stored == [float(v) for v in value])
            )
    path = tmp_path_factory.mktemp("toml") / "c.toml"
    path.write_text(config.to_toml(cfg))
    assert config.load(path) == cfg
    assert config.from_dict(config.to_dict(cfg)) == cfg
    hash(cfg)


# --- hostile genomes through the SSGA with the real fitness -------------------

N, K, GENERATIONS = 8, 2, 3
FIT_CONFIG = fitness.FitnessConfig(n_steps=20, warmup_steps=5)
BOUNDS = genome.GenomeBounds()
HOSTILE = [
    math.nan,
    math.inf,
    -math.inf,
    1e30,
    -1e30,
    float(np.finfo(np.float32).max),
    float(-np.finfo(np.float32).max),
    50.0,
    -50.0,
    1e-45,
]


@jax.jit
def evolve_hostile(key, genes):
    """Initial evaluation and GENERATIONS of the SSGA, k = K, real fitness.

    Returns the initial fitness and terms, the final state, and per generation
    whether the best genome is finite and its fitness.
    """
    params = fitness.default_params()
    osc = oscillator.default_params()

    def evaluate(g):
        r = fitness.evaluate(g, params, FIT_CONFIG, osc)
        return r.fitness, r.terms

    fit0, terms0 = evaluate(genes)
    state = ssga.init(key, genes, fit0, terms0)
    cfg = ssga.SSGAConfig(
        n_generations=GENERATIONS, n_children=K, alpha=0.5, beta=0.5, r_max=0.5
    )
    low, high = jnp.asarray(BOUNDS.low()), jnp.asarray(BOUNDS.high())

    def body(s, _):
        s, m = ssga.generation(s, evaluate, cfg, low, high)
        best_finite = jnp.all(jnp.isfinite(s.genes[m["best_index"]]))
        return s, (best_finite, m["best"])

    state, (best_finite, best) = jax.lax.scan(body, state, None, length=GENERATIONS)
    return fit0, terms0, state, best_finite, best


@st.composite
def hostile_population(draw, walking):
    seed = draw(st.integers(0, 2**16))
    genes = np.array(genome.sample(jax.random.key(seed), N, BOUNDS))
    genes[draw(st.integers(0, N - 1))] = walking  # one genome that surely walks
    walker_row = int(np.nonzero((genes == walking).all(1))[0][0])
    hostile_rows = draw(
        st.lists(
            st.integers(0, N - 1).filter(lambda r: r != walker_row),
            min_size=1,
            max_size=N - 1,
            unique=True,
        )
    )
    for row in hostile_rows:
        cells = draw(st.lists(st.integers(0, 52), min_size=1, max_size=53))
        for col in cells:
            genes[row, col] = draw(st.sampled_from(HOSTILE))
    return genes.astype(np.float32), draw(st.integers(0, 2**16))


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_hostile_genomes_never_nan_never_best(walking_genes, data):
    genes, key_seed = data.draw(hostile_population(walking_genes))
    fit0, terms0, state, best_finite, best = evolve_hostile(
        jax.random.key(key_seed), jnp.asarray(genes)
    )
    fit0, terms0 = np.asarray(fit0), np.asarray(terms0)
    # Never a NaN fitness: invalid genomes and walks score WORST_FITNESS.
    assert np.all(np.isfinite(fit0)) and np.all(np.isfinite(terms0))
    bad = ~np.isfinite(genes).all(1)
    assert np.all(fit0[bad] == fitness.WORST_FITNESS)
    final = np.asarray(state.fitness)
    assert not np.any(np.isnan(final))
    # A non-finite genome is never the best, at any generation.
    assert np.all(np.asarray(best_finite))
    assert np.isfinite(genes[int(ssga.argbest(jnp.asarray(fit0)))]).all()
    # Elitism: the best never gets worse, and it is a real walk.
    best = np.asarray(best)
    assert best[0] <= fit0.min() and np.all(np.diff(best) <= 0)
    assert best[-1] < fitness.WORST_FITNESS
    out = np.asarray(state.genes)
    assert np.isfinite(out[int(ssga.argbest(state.fitness))]).all()


def test_all_invalid_population_prefers_a_finite_elite():
    genes = jnp.zeros((4, genome.N_GENES)).at[0].set(jnp.nan)
    fit = jnp.full((4,), fitness.WORST_FITNESS, jnp.float32)
    state = ssga.init(jax.random.key(0), genes, fit, jnp.zeros((4, N_TERMS)))
    best = int(ssga.argbest(state.fitness))
    assert np.isfinite(np.asarray(state.genes[best])).all()
