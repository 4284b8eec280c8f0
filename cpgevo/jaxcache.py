"""Where JAX keeps its persistent compilation cache (CPU compiles are slow).

One rule for the command line, the experiments, the benchmarks and the tests:
``$CPGEVO_JAX_CACHE`` if set, else ``~/.cache/cpgevo/jax`` (outside the
checkout); ``off`` (or an empty value) turns the cache off.
"""

from __future__ import annotations

import os

MIN_COMPILE_TIME_S = 0.5  # programs that compile faster are not stored


def cache_dir() -> str | None:
    """The cache folder, or None when ``CPGEVO_JAX_CACHE`` turns it off."""
    cache = os.environ.get(
        "CPGEVO_JAX_CACHE",
        os.path.join(os.path.expanduser("~"), ".cache", "cpgevo", "jax"),
    )
    if cache and cache.lower() != "off":
        return cache
    return None


def setup() -> str | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir`.

    Call before the first compile. Returns the folder (None: cache off).
    """
    import jax  # here, so the command line starts without importing jax

    cache = cache_dir()
    if cache is not None:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update(
            "jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S
        )
    return cache
