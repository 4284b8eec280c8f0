"""Which joint reading? The paper's Table IV genome under all 16 readings.

Table I leaves open which hip neuron pair drives pitch and which roll, which
gain gene scales which, and the signs (docs/decisions.md, "The joint
reading"). For each of the 16 readings (pitch pair x pitch gain x pitch sign x
roll sign; the knee is always ``-theta``) this prints, for Table IV:

- on the planar walker without the crossing rule (the paper's walker): the
  fitness (paper weights), forward distance and steps in the 5 s scored, the
  smallest lateral gap between the soles (negative: the feet cross);
- the same with the crossing rule (``gait.leg_targets(..., feet)``);
- in MuJoCo C (float64, arms at 0): the first fall from the standing start
  and the median over 8 starts with 0.02 rad joint noise.

    python experiments/joint_reading.py
"""

from __future__ import annotations

import argparse
import itertools
import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo import jaxcache
from cpgevo.body import humanoid, walk3d
from cpgevo.cpg import gait, genome, oscillator
from cpgevo.model.robot import foot_geometry, load_robot
from cpgevo.planar import fitness, walker2d


def neuron_outputs(genes, n_steps: int):
    """``y[n_steps + 1, 12]`` from rest (the start pose first) and ``mu[3]``."""
    W, mu = genome.decode(jnp.asarray(genes, jnp.float32))
    s0 = oscillator.default_state()
    ys = oscillator.simulate(W, oscillator.default_params(), n_steps, s0)[0]
    return jnp.concatenate([oscillator.output(s0.x)[None], ys]), mu


@partial(jax.jit, static_argnums=(2, 3, 4))
def _walk(ys, mu, reading, with_rule, config):
    feet = foot_geometry(load_robot())
    qs = gait.leg_targets(ys, mu, reading, feet if with_rule else None)
    geom = walker2d.geometry()

    def body(st, q):
        st, obs = walker2d.step(geom, st, q)
        return st, obs.trunk[0]

    st, xs = jax.lax.scan(body, walker2d.init(geom, qs[0]), qs[1:])
    res = fitness.score_trajectory(qs[1:], config=config)
    forward = xs[-1] - xs[config.warmup_steps - 1]
    return res.fitness, forward, st.n_steps, jnp.min(gait.sole_gap(feet, qs))


def readings():
    for pp, pg, ps, rs in itertools.product((0, 1), (0, 1), (1, -1), (1, -1)):
        yield gait.Reading(f"pitch{pp}-g{pg}-{ps:+d}{rs:+d}", pp, pg, ps, rs)


def table(genes, starts: int = 8, noise: float = 0.02, seconds: float = 10.0):
    config = fitness.default_config()
    total = config.warmup_steps + config.n_steps
    ys, mu = neuron_outputs(genes, total)
    env = humanoid.HumanoidEnv()
    n3 = int(round(seconds / oscillator.CONTROL_PERIOD_S))
    ys3, _ = neuron_outputs(genes, n3)
    rows = []
    for r in readings():
        free = [float(x) for x in _walk(ys, mu, r, False, config)]
        rule = [float(x) for x in _walk(ys, mu, r, True, config)]
        q3 = np.asarray(gait.leg_targets(ys3[1:], mu, r, env.feet))[None]
        stand = walk3d.c_walk(env, q3)["first_fall_s"][0]
        noisy = walk3d.c_walk(env, np.repeat(q3, starts, 0), noise, seed=1)
        rows.append((r, free, rule, stand, float(np.median(noisy["first_fall_s"]))))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--starts", type=int, default=8, help="noisy 3-D starts (8)")
    a = p.parse_args(argv)
    jaxcache.setup()
    print(
        "| hip pitch on | pitch gain | pitch sign | roll sign | no rule: fitness "
        "| fwd (m) | steps | min sole gap (mm) | rule: fitness | fwd (m) "
        "| C first fall (s) | C median, 8 noisy (s) |"
    )
    print("| --- " * 12 + "|")
    for r, free, rule, stand, noisy in table(genome.paper_genome(), a.starts):
        pair = "3-4 / 7-8" if r.pitch_pair else "1-2 / 5-6"
        print(
            f"| {pair} | G5{r.pitch_gain + 1} | {r.pitch_sign:+d} | "
            f"{r.roll_sign:+d} | {free[0]:.4f} | {free[1]:+.2f} | {int(free[2])} | "
            f"{1000 * free[3]:+.0f} | {rule[0]:.4f} | {rule[1]:+.2f} | "
            f"{stand:.2f} | {noisy:.2f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
