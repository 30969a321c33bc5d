"""The physical limits of the arm and the plausibility settings every limited run applies.

One table, no heavy imports (the deployment config reads its [limits] defaults from here):
:data:`PUMA560` (joint range, speed, the drives' max torque 0x6072 x rated torque 0x6076,
following error) and :data:`PLAUSIBILITY` (stale hold, NN guard, encoder and F/T plausibility).
:func:`firmware_py.safety.run_safety` turns them into the SafetyConfig of a run.
"""
from __future__ import annotations

from dataclasses import dataclass

#: F/T status bits that make a frame invalid by default (drivers/ft_protocol.py: STATUS_SATURATED
#: 0x01, STATUS_OVERTEMPERATURE 0x02, STATUS_SUPPLY_FAULT 0x20); a test checks the values
FT_STATUS_INVALID = 0x01 | 0x02 | 0x20


@dataclass(frozen=True)
class RobotLimits:
    """Physical limits of one arm, per joint: range (rad), speed (rad/s), actuator max torque
    (N m) and the largest deviation from the reference any controller of this package shows
    on the thesis trajectories (rad). ``rated_torque`` (0x6076) and ``max_torque_permille``
    (0x6072) of the drives give ``tau_max``."""

    name: str
    q_min: tuple
    q_max: tuple
    qd_max: tuple
    rated_torque: tuple            # N m (0x6076)
    max_torque_permille: tuple     # per mille of rated (0x6072)
    tau_rate_max: tuple            # N m/s
    following_error_max: tuple     # rad

    @property
    def tau_max(self) -> tuple:
        return tuple(r * p / 1000.0 for r, p in zip(self.rated_torque, self.max_torque_permille))


#: The 3-link PUMA 560-like arm (docs/model.md): the thesis trajectories' envelope with margin
#: (measured on every scheme: q1 -0.8..1.43, q2 -0.18..0.93, q3 -2.18..0.49 rad), 4 rad/s, the
#: drives' rated torques 100 / 200 / 100 N m (drivers.can_drives.DEFAULT_RATED_TORQUE) with a
#: 3x peak (0x6072 = 3000 per mille; the emulator's amplifiers saturate there too): 300 / 600 /
#: 300 N m, enough for every working scheme (the largest command, TDC on the rectangular steps
#: with the 10 kg payload, is 264 / 541 / 218 N m). Following error 1 rad: the rectangular
#: trajectory's 0.3 rad steps and the Ch. 4 schemes' lag behind q_d (up to 0.94 rad, Ishiguro
#: on the composite path) pass; an arm that falls or runs away does not.
PUMA560 = RobotLimits(name="puma560-3", q_min=(-2.8, -1.0, -3.0), q_max=(2.8, 2.5, 0.5),
                      qd_max=(4.0,) * 3, rated_torque=(100.0, 200.0, 100.0),
                      max_torque_permille=(3000.0,) * 3, tau_rate_max=(1e5,) * 3,
                      following_error_max=(1.0,) * 3)


def robot_limits(params=None) -> RobotLimits:
    """The limits of the arm ``params`` (a :class:`firmware_py.model.RobotParams`) describes:
    its own ``limits`` attribute when it has one (an arm from a URDF), else the PUMA 560 table
    (the one arm of the thesis; payload and friction do not change its limits)."""
    lim = getattr(params, "limits", None)
    return lim if isinstance(lim, RobotLimits) else PUMA560



#: Plausibility and reaction settings of every limited run (values: docs/reliability.md)
PLAUSIBILITY = dict(stale_hold=2, nn_guard=True, nn_output_bound=1e3, nn_weight_bound=1e3,
                    encoder_jump_margin=0.05, encoder_consistency_margin=0.02,
                    encoder_consistency_window_s=0.05, encoder_frozen_frames=5,
                    encoder_frozen_speed=0.05, force_frozen_frames=10, force_max=1000.0,
                    moment_max=100.0, force_status_mask=FT_STATUS_INVALID, resume=True)



#: following-error bound of an arm from a URDF (rad, every joint): the PUMA table's
ARM_FOLLOWING_ERROR = 1.0
#: torque-rate bound of an arm from a URDF (N m/s, every joint): the PUMA table's
ARM_TAU_RATE = 1e5


def arm_limits(arm) -> RobotLimits:
    """The limits of an arm from a URDF (:class:`firmware_py.model.urdf.Arm`): its joints'
    <limit> lower / upper / velocity / effort (inf where the URDF gives none); the drives'
    rated torque 0x6076 is a third of the effort limit and their peak 0x6072 3000 per mille
    (the PUMA drives' 3x peak), so ``tau_max`` is the effort limit, as the emulator's drives
    of that arm report over SDO. Following error and torque rate: the PUMA table's."""
    n = arm.n

    def tup(v):
        return tuple(float(x) for x in v)
    return RobotLimits(name=arm.name, q_min=tup(arm.lower), q_max=tup(arm.upper),
                       qd_max=tup(arm.velocity), rated_torque=tup(arm.effort / 3.0),
                       max_torque_permille=(3000.0,) * n, tau_rate_max=(ARM_TAU_RATE,) * n,
                       following_error_max=(ARM_FOLLOWING_ERROR,) * n)
