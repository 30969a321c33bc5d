"""The scalar-state slots of a force controller, after the Cartesian base's (shared by the numpy
reference in force.controllers and the compiled step in force.fused)."""
from firmware_py.cartesian.kernels import C_SIZE

# contact latch, first contact time (NaN = none yet), sensed / desired normal force, Delta x_r,
# RAIC's Omega, NN started, position hold, capture the hold point at the next cycle, blend
# cycles left
(F_INC, F_CT, F_FE, F_FD, F_DXR, F_OMEGA, F_NNS, F_HOLD, F_CAP, F_BLEND) = range(C_SIZE, C_SIZE + 10)
F_SIZE = C_SIZE + 10
