"""Cartesian-space control (Ch. 6): the task-space base (kinematics, D*/h* mapping, singularity
guard), computed torque in Cartesian space and the NN compensation Schemes 1-4, the non-model
Cartesian FEL and RCT (filters 1, 2), and the Cartesian task table."""
from firmware_py.cartesian.base import CartesianController, SINGULAR_POLICIES
from firmware_py.cartesian.table import CartesianTable, circle_table

__all__ = ["CartesianController", "SINGULAR_POLICIES", "CartesianTable", "circle_table"]
