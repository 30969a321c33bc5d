"""A calibration session: the real drivers against a freshly started emulator (or a bus).

:class:`Session` starts the emulator (lockstep; ``virtual``: a thread on python-can's virtual
bus, ``socketcand``: the ``python -m hil.emulator`` process on 127.0.0.1, a tool passed as
``--tool``), opens
:class:`drivers.can_drives.CanDriveSet` (and with ``ft`` the :class:`SerialForceSensor`),
enables the drives and offers one control cycle at a time (:meth:`Session.cycle`) plus a
servo (:meth:`Session.servo`: computed torque on the nominal model + PID) that the procedures
use to hold poses and follow set-points. ``contact`` = (surface kind, k_e N/m, relative F/T
noise) puts a contact environment (:class:`hil.environment.Environment`, default geometry) into
the emulator. ``hidden`` are the emulator's drawn imperfections:
known only because the emulator is ours, used to score the estimates, never by a procedure.
"""
from __future__ import annotations

import os

import numpy as np

from drivers.can_drives import CanDriveSet, DriveCalibration
from firmware_py.errors import ConfigError
from firmware_py.model import RobotModel, nominal

TRANSPORTS = ("virtual", "socketcand")


class Session:
    def __init__(self, *, seed: int = 0, transport: str = "virtual", imperfections: str = "default",
                 q0=(0.0, 0.0, 0.0), period: float = 0.005, ft: bool = False, tool: bool = False,
                 calibration: DriveCalibration | None = None, torque_offset=None,
                 uncertainty: bool = True, contact=None):
        from hil.imperfections import Imperfections, draw_tool

        if transport not in TRANSPORTS:
            raise ConfigError("transport", transport, "one of " + ", ".join(TRANSPORTS))
        self.T = period
        self.t = 0.0
        self.seed = seed
        overrides = draw_tool(seed) if tool else {}
        self.hidden = Imperfections.seeded(seed, imperfections, **overrides)
        self.model = RobotModel(nominal())
        # the servo's gains follow the joint inertia (a 5 kg design payload: a guess is enough)
        self._gain_model = RobotModel(nominal().replace(payload=5.0))
        self._d_ref = np.diag(self._gain_model.inertia(np.zeros(3))).copy()
        self.offset = np.zeros(3) if torque_offset is None else np.array(torque_offset, float)
        self.thread = self.proc = self.sensor = self.ds = None
        self._tmp = None
        try:
            self._start(transport, imperfections, q0, ft, overrides, calibration, uncertainty,
                        contact)
        except BaseException:
            self.close()
            raise
        self.q = np.zeros(3)
        self.qd = np.zeros(3)
        self.wrench = np.zeros(6)
        self.integral = np.zeros(3)
        self.ds.read(self.q, self.qd)
        self._read_ft()

    def _start(self, transport, imperfections, q0, ft, overrides, calibration, uncertainty,
               contact):
        common = dict(calibration=calibration, read_timeout=0.5, time_fn=lambda: self.t,
                      enable_timeout=5.0, probe_timeout=0.2)
        if transport == "virtual":
            from hil.emulator import EmulatorThread, make_emulator

            env = noise_pct = None
            if contact is not None:
                from hil.environment import Environment

                env, noise_pct = Environment(contact[0], contact[1]), contact[2]
            emu, ft_dev = make_emulator(period=self.T, q0=q0, seed=self.seed,
                                        imperfections=imperfections, ft=ft,
                                        uncertainty=uncertainty, contact=env,
                                        ft_noise_pct=noise_pct or 0.0,
                                        imperfection_overrides=overrides, truth_capacity=1 << 16)
            channel = f"nnctl-calibrate-{os.getpid()}-{id(emu)}"
            self.thread = EmulatorThread(emu, channel, ft=ft_dev).start()
            self.ds = CanDriveSet(interface="virtual", channel=channel, **common)
            ft_path = ft_dev.path if ft_dev is not None else None
        else:
            from hil.runner import EmulatorProcess

            argv = ["--transport", "socketcand", "--port", "0", "--clock", "lockstep",
                    "--period", repr(self.T), "--q0", ",".join(repr(float(v)) for v in q0),
                    "--seed", str(self.seed), "--imperfections", imperfections,
                    "--exit-on-disconnect", "--exit-on-stdin-eof"] + ([] if ft else ["--no-ft"])
            if not uncertainty:
                argv.append("--no-uncertainty")
            if contact is not None:    # a surface in the process (hidden from the procedure)
                argv += ["--contact", contact[0], "--contact-ke", repr(float(contact[1])),
                         "--ft-noise-pct", repr(float(contact[2]))]
            if overrides:          # the tool drawn for this seed, mounted on the process's sensor
                argv += ["--tool", ",".join(repr(float(v)) for v in
                                            (overrides["tool_mass"], *overrides["tool_cog"]))]
            self.proc = EmulatorProcess(argv)
            ep = self.proc.info["endpoints"]
            sc = ep["socketcand"]
            self.ds = CanDriveSet(interface="socketcand", channel=sc["channel"],
                                  bus_kwargs={"host": sc["host"], "port": sc["port"]}, **common)
            ft_path = ep.get("ft")
        if ft:
            from drivers.serial_ft import SerialForceSensor

            self.sensor = SerialForceSensor(ft_path, read_timeout=0.2)
            self.sensor.clear_tare()
        self.ds.enable()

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
        from hil.imperfections import STATUSWORD_INDEX_BIT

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
    def sdo_upload(self, joint: int, index: int, sub: int = 0) -> int:
        """SDO upload from the drive of ``joint`` (between cycles) with the canopen library's
        client (expedited or segmented; the value decoded per the drive's EDS). An abort or no
        answer: ConfigError('sdo 0xIIII:S', ...)."""
        return self.ds.sdo_read(joint, index, sub)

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
        if self.thread is not None:
            self.thread.stop()
            self.thread = None
        if self.proc is not None:
            self.proc.stop(timeout=5.0)
            self.proc.close()
            self.proc = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
