"""The controller: the Matsuoka oscillator (Eqs. 1-3), the 53-gene layout
(Table I, Eq. 7), joint targets (Eqs. 4-6) and one control cycle of them.

The lowest layer: it imports only jax, numpy and ``cpgevo.errors``.
"""
