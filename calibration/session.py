"""A calibration session: one control cycle at a time on hardware the caller hands in.

The procedures (encoders, amplifiers, force sensor, tool, payload, stiffness) are written against
this class and the driver interfaces only: the drive set (and F/T sensor) may be the robot's or
an emulator's (``hil.calibration_campaign`` starts one and hands it in). :meth:`Session.cycle`
sends a torque and reads the next sample; :meth:`Session.servo` (computed torque on the nominal
model + PID) holds poses and follows set-points.
"""
from __future__ import annotations


import numpy as np

from drivers.cia402 import STATUSWORD_INDEX_BIT
from firmware_py.model import RobotModel, nominal


class Session:
    """One control cycle at a time on handed-in hardware, plus the servo the procedures use.

    ``ds``: the drive set (:class:`drivers.can_drives.CanDriveSet`, enabled); ``sensor``: the F/T
    sensor or None; ``period``: the cycle time; ``torque_offset``: the calibrated amplifier
    offsets (N m) subtracted from every command; ``hidden``: the emulator's drawn imperfections
    when the hardware is our emulator (used to score the estimates, never by a procedure);
    ``on_close``: called after the drivers are closed (e.g. stop the emulator).
    """

    def __init__(self, ds, *, sensor=None, period: float = 0.005, torque_offset=None,
                 hidden=None, on_close=None):
        self.T = period
        self.t = 0.0
        self.ds = ds
        self.sensor = sensor
        self.hidden = hidden
        self._on_close = on_close
        self.model = RobotModel(nominal())
        # the servo's gains follow the joint inertia (a 5 kg design payload: a guess is enough)
        self._gain_model = RobotModel(nominal().replace(payload=5.0))
        self._d_ref = np.diag(self._gain_model.inertia(np.zeros(3))).copy()
        self.offset = np.zeros(3) if torque_offset is None else np.array(torque_offset, float)
        self.q = np.zeros(3)
        self.qd = np.zeros(3)
        self.wrench = np.zeros(6)
        self.integral = np.zeros(3)
        self.ds.read(self.q, self.qd)
        self._read_ft()

    # ------------------------------------------------------------------------------ cycle
    def _read_ft(self):
        if self.sensor is not None:
            self.sensor.read(self.wrench)

    def cycle(self, tau) -> None:
        """Send ``tau`` (N m, minus the calibrated amplifier offset), close the cycle, read the
        next sample into ``self.q``, ``self.qd`` (and ``self.wrench``)."""
        self.ds.write(np.asarray(tau, float) - self.offset)
        self.t += self.T
        self.ds.read(self.q, self.qd)
        self._read_ft()
        if self.ds.fault is not None:
            raise RuntimeError(f"drive fault during calibration: {self.ds.fault}")

    def index_bits(self) -> np.ndarray:
        return np.array([(sw & STATUSWORD_INDEX_BIT) != 0 for sw in self.ds.statusword])

    def counts(self) -> np.ndarray:
        """Raw position counts of the last sample (undoing the driver's conversion)."""
        cal = self.ds.calibration
        return self.q * np.array(cal.counts_per_rad) + np.array(cal.zero_offset_counts)

    #: joint-space PID gains in torque units (N m/rad, N m s/rad, N m/(rad s)) on top of the
    #: nominal computed torque: stiff, because the smoothed Coulomb friction of the plant acts
    #: like a ~2500 N m s/rad damper at low speed (a soft servo creeps for seconds)
    KP = np.array([8000.0, 8000.0, 3000.0])
    KD = np.array([300.0, 300.0, 80.0])
    KI = np.array([16000.0, 16000.0, 6000.0])

    def servo_torque(self, qr, qdr=None, qddr=None, extra=None):
        """tau = D(q) qddr + h(q, qd) + KP e + KD e' + KI int e (nominal model)."""
        qr = np.asarray(qr, float)
        qdr = np.zeros(3) if qdr is None else np.asarray(qdr, float)
        qddr = np.zeros(3) if qddr is None else np.asarray(qddr, float)
        e = qr - self.q
        self.integral += e * self.T
        tau = self.model.inertia(self.q) @ qddr + self.model.bias(self.q, self.qd)
        sc = np.diag(self._gain_model.inertia(self.q)) / self._d_ref   # gain schedule
        tau += sc * (self.KP * e + self.KD * (qdr - self.qd) + self.KI * self.integral)
        if extra is not None:
            tau = tau + extra
        return tau

    def servo(self, qr, qdr=None, qddr=None, extra=None) -> None:
        self.cycle(self.servo_torque(qr, qdr, qddr, extra=extra))

    def move(self, q_goal, duration: float, settle: float = 0.0) -> None:
        """Quintic (min-jerk) move from the present set-point to ``q_goal``, then hold."""
        q_start = self.q.copy() if not hasattr(self, "_qr") else self._qr.copy()
        q_goal = np.asarray(q_goal, float)
        n = max(1, int(round(duration / self.T)))
        for k in range(1, n + 1):
            s = k / n
            p = 10 * s**3 - 15 * s**4 + 6 * s**5
            v = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration
            a = (60 * s - 180 * s**2 + 120 * s**3) / duration**2
            self._qr = q_start + (q_goal - q_start) * p
            self.servo(self._qr, (q_goal - q_start) * v, (q_goal - q_start) * a)
        self.hold(settle)

    def hold(self, duration: float) -> None:
        if not hasattr(self, "_qr"):
            self._qr = self.q.copy()
        for _ in range(int(round(duration / self.T))):
            self.servo(self._qr)

    # ------------------------------------------------------------------------------ SDO
    def torque_actual_permille(self, joint: int) -> int:
        """0x6077 torque actual value of the last sample (TPDO2), per mille of rated torque."""
        return self.ds.torque_actual_permille[joint]

    # ------------------------------------------------------------------------------ close
    def close(self) -> None:
        for obj in (self.sensor, self.ds):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001 - closing must not raise
                    pass
        self.sensor = self.ds = None
        if self._on_close is not None:
            on_close, self._on_close = self._on_close, None
            on_close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
