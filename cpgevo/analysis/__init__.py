"""Analyses of evolved gaits: 3-D screening, connection importance and
pruning, the arm-balance learner (Eqs. 15-20) and its comparison."""
