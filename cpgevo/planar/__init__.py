"""The paper's planar kinematic walker (Section III.B) and its fitness
(Eqs. 8-13) over whole populations. Never imported by the 3-D body."""
