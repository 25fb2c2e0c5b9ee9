"""MEMS tweezers for the viscoelastic characterisation of soft samples.

Physics of the gripper of Di Giamberardino et al., Micromachines 2018, 9(1), 15, its
simulated and hardware-backed backends, the regulator and the measurement pipeline.
"""

__version__ = "0.1.0"
