"""cpgevo: evolved Matsuoka-oscillator gaits for a kid-size biped, in JAX.

The package is layered, lower layers first (docs/design.md; the order is
checked by tests/test_layers.py): ``cpg`` (oscillator, genome, gait,
controller), ``model`` (the robot), ``measure`` (kinematics, ZMP, fitness
terms, stability), ``plots``, ``planar`` (walker, fitness), ``body`` (the 3-D
robot), ``evolve`` (GA and driver), ``analysis``, and ``cli``.

Until 0.2 the flat module names of 0.1 (``cpgevo.oscillator``,
``cpgevo.ssga``, ...) still import: each is the moved module itself (the
same object, so attributes and patches agree), with a DeprecationWarning.
"""

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

__version__ = "0.1.0"

# The modules of 0.1 and the layer each moved to (docs/design.md).
MOVED = {
    "oscillator": "cpg", "genome": "cpg", "gait": "cpg", "controller": "cpg",
    "robot": "model",
    "stability": "measure",
    "walker2d": "planar", "fitness": "planar",
    "humanoid": "body", "walk3d": "body", "fitness3d": "body", "feedback": "body",
    "physics": "body", "render": "body",
    "ssga": "evolve", "evolution": "evolve", "config": "evolve",
    "checkpoint": "evolve", "runfolder": "evolve", "artifacts": "evolve",
    "memory": "evolve", "sharding": "evolve", "multihost": "evolve",
    "screen": "analysis", "connections": "analysis",
    "connections_run": "analysis", "balance": "analysis",
    "balance_run": "analysis", "balance_compare": "analysis",
}  # fmt: skip


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves ``cpgevo.<old name>`` to the module at its new place."""

    def __init__(self):
        self._own_spec = {}

    def find_spec(self, fullname, path=None, target=None):
        head, _, name = fullname.partition(".")
        if head == __name__ and name in MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        name = spec.name.partition(".")[2]
        new = f"{__name__}.{MOVED[name]}.{name}"
        warnings.warn(
            f"{spec.name} moved to {new}; the old name goes in 0.2",
            DeprecationWarning,
            stacklevel=2,
        )
        module = importlib.import_module(new)
        self._own_spec[spec.name] = module.__spec__
        return module

    def exec_module(self, module):
        # Already executed at its new place; the import system has just set
        # its __spec__ to the old name's: give it back its own.
        module.__spec__ = self._own_spec.pop(module.__spec__.name)


sys.meta_path.insert(0, _MovedModules())
