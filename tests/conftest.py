"""Shared test settings: strict numerics and a persistent compile cache."""

import os

import jax
import pytest

from cpgevo import jaxcache

jax.config.update("jax_numpy_rank_promotion", "raise")
jaxcache.setup()  # $CPGEVO_JAX_CACHE (``off`` disables it), as the CLI does
# Start JAX's backends now, so that a test's in-process `cli.main(["evolve",
# ...])` never turns on one CPU device per core for the tests after it
# (`sharding.use_every_core` changes nothing once they exist); the CLI in a
# subprocess uses every core, as it does for a user.
jax.devices()


@pytest.fixture(scope="session")
def rng():
    import numpy as np

    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def walking_genes():
    """A genome that walks: the best of an SSGA run (tests/fixtures/)."""
    import json
    from pathlib import Path

    import numpy as np

    path = Path(__file__).parent / "fixtures" / "walking_genome.json"
    return np.asarray(json.loads(path.read_text())["genes"], np.float32)


# CI runs the same hypothesis examples every time (CI=true); locally they vary.
if os.environ.get("CI"):
    from hypothesis import settings

    settings.register_profile("ci", derandomize=True, print_blob=True)
    settings.load_profile("ci")
