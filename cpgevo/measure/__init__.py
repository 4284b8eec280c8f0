"""What every walker measures: leg kinematics, the ZMP, the fitness terms.

Below the planar walker and the 3-D body, so that both use the same
measurements without one importing the other.
"""
