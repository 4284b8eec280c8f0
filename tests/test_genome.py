"""The gene map (Table I, Eq. 7) against the corrected tables (docs/decisions.md)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cpgevo.cpg import genome
from cpgevo.errors import ConfigError

# The reading notes' Table IV genes, written out independently of genome.py.
TABLE_IV_GENES = {
    4: 2.09, 6: 3.07, 7: 0.87, 9: 3.45, 11: 1.96, 13: 3.50, 14: 2.21, 15: 1.65,
    17: 1.58, 18: 0.67, 19: 0.43, 20: 1.50, 21: 0.23, 25: 1.39, 28: 0.51,
    30: 0.92, 31: 2.92, 32: 3.32, 33: 1.02, 35: 0.38, 36: 2.02, 37: 1.23,
    38: 2.92, 39: 1.97, 41: 1.09, 43: 2.77, 44: 3.50, 46: 2.89, 47: 2.81,
    48: 0.80, 49: 1.97,
}  # fmt: skip


def test_table_i_structure():
    t = genome.TABLE_I
    counts = np.bincount(t.ravel(), minlength=51)
    assert np.all(counts[1:] == 2)  # every gene 1..50 appears exactly twice
    assert np.all(np.diag(t) == 0)  # no self-connections
    assert np.all(t[8:, :8] == 0)  # knee neurons never drive hip neurons
    # The text's example: G41 is the weight from 1 to 12 and from 5 to 10.
    assert t[0, 11] == 41 and t[4, 9] == 41
    # The reading notes' corrections: row 1 col 9 and row 5 col 11 are G29.
    assert t[0, 8] == 29 and t[4, 10] == 29
    # Leg swap symmetry: entry (src, dst) equals (swap src, swap dst).
    s = genome.LEG_SWAP
    np.testing.assert_array_equal(t[np.ix_(s, s)], t)


def test_paper_genome_decodes_to_table_iv():
    genes = genome.paper_genome()
    for j in range(50):
        if j + 1 in TABLE_IV_GENES:
            assert genes[j] == pytest.approx(TABLE_IV_GENES[j + 1])
        else:
            assert genes[j] <= 0
    np.testing.assert_allclose(genes[50:], [1.069, 1.389, 2.830], rtol=1e-6)
    W, mu = genome.decode(genes)
    np.testing.assert_array_equal(np.asarray(W), genome.TABLE_IV.T)
    np.testing.assert_allclose(mu, [1.069, 1.389, 2.830], rtol=1e-6)
    # Destination rows: W[i, j] is from j to i. Table IV row 1 (source 1) to 5 is 2.09.
    assert W[4, 0] == pytest.approx(2.09)


def test_nonpositive_weight_gene_means_no_connection():
    genes = np.full(53, 1.0, np.float32)
    genes[40] = -0.5  # G41
    genes[0] = 0.0  # G1
    W, _ = genome.decode(genes)
    assert W[11, 0] == 0 and W[9, 4] == 0  # G41: 1 -> 12, 5 -> 10
    assert W[1, 0] == 0 and W[5, 4] == 0  # G1: 1 -> 2, 5 -> 6
    assert W[2, 0] == 1.0
    assert int((np.asarray(W) > 0).sum()) == 96


genomes = arrays(
    np.float32, (53,), elements=st.floats(-3.5, 3.5, width=32, allow_nan=False)
)


@settings(max_examples=60, deadline=None)
@given(genomes)
def test_decode_is_symmetric_under_leg_swap(genes):
    W, _ = genome.decode(genes)
    W = np.asarray(W)
    s = genome.LEG_SWAP
    np.testing.assert_array_equal(W[np.ix_(s, s)], W)
    assert np.all(W >= 0)


def test_batched_decode_equals_loop():
    genes = genome.sample(jax.random.key(0), 24).reshape(2, 3, 4, 53)
    W, mu = genome.decode(genes)
    assert W.shape == (2, 3, 4, 12, 12) and mu.shape == (2, 3, 4, 3)
    flat = genes.reshape(-1, 53)
    for k, g in enumerate(flat):
        Wk, muk = genome.decode(g)
        np.testing.assert_array_equal(W.reshape(-1, 12, 12)[k], Wk)
        np.testing.assert_array_equal(mu.reshape(-1, 3)[k], muk)
    np.testing.assert_array_equal(jax.jit(genome.decode)(genes)[0], W)


def test_sample_and_clip_respect_bounds():
    bounds = genome.GenomeBounds(
        weight_min=-1.0, weight_max=2.0, gain_min=1.0, gain_max=1.5
    )
    genes = np.asarray(genome.sample(jax.random.key(3), 500, bounds))
    assert genes.shape == (500, 53)
    assert genes[:, :50].min() >= -1.0 and genes[:, :50].max() <= 2.0
    assert genes[:, 50:].min() >= 1.0 and genes[:, 50:].max() <= 1.5
    assert genes[:, :50].std() > 0.5  # spread over the range, not a constant
    wild = jnp.full((2, 53), 100.0).at[1].set(-100.0)
    clipped = np.asarray(genome.clip(wild, bounds))
    assert np.all(clipped[0, :50] == 2.0) and np.all(clipped[1, 50:] == 1.0)
    same = np.asarray(genome.sample(jax.random.key(3), 500, bounds))
    np.testing.assert_array_equal(genes, same)


def test_bad_input():
    with pytest.raises(ConfigError, match="genes"):
        genome.decode(np.zeros(52))
    with pytest.raises(ConfigError, match="weight_min"):
        genome.GenomeBounds(weight_min=4.0)
    with pytest.raises(ConfigError, match="gain_max"):
        genome.GenomeBounds(gain_max=float("nan"))
    with pytest.raises(ConfigError, match="n must"):
        genome.sample(jax.random.key(0), 0)
