"""The calibration file: one versioned TOML document, written atomically, validated on load.

Layout (schema version 1)::

    checksum = "sha256:<hex of every byte after this first line>"
    schema = "firmware_py-calibration"
    schema_version = 1
    robot_id = "emulator-seed-3"
    created = "2025-01-01T12:00:00Z"        # last write
    [encoders.zero_offset_counts]
    estimate = [12.0, -40.0, 7.0]
    uncertainty = [0.5, 0.5, 0.5]
    unit = "counts"
    procedure = "encoders"
    date = "2025-01-01T12:00:00Z"
    ...

Every value is a table ``[SECTION.NAME]`` with ``estimate`` (a number or a list of numbers),
``uncertainty`` (same shape, >= 0), ``unit``, ``procedure`` and ``date``. Sections and names are
free-form but the consumers (:meth:`CalibrationFile.drive_calibration`, ...) look up the ones the
procedures write (docs/calibration.md).

Writing (:func:`save`): the whole text is built in memory, written to a temp file in the same
directory (``O_EXCL | O_NOFOLLOW``, an unpredictable name: :func:`firmware_py.files.atomic_write`),
flushed and fsync'ed, then ``os.replace``'d over ``PATH`` (atomic on POSIX) and
the directory fsync'ed: a run interrupted at any point leaves either the previous file or the new
one, never a mixture. Reading (:func:`load`) refuses, with a named error (all are
:class:`~firmware_py.errors.ConfigError`, so the CLI exits 2):

* :class:`CalibrationCorrupt` - not UTF-8 / not TOML / a value of the wrong type or shape;
* :class:`CalibrationTruncated` - the checksum line is missing or does not match the content
  (a file cut short or edited by hand: the checksum covers every byte);
* :class:`CalibrationVersionError` - another schema or schema version;
* :class:`CalibrationImplausible` - a value outside its physical range (:data:`RANGES`: every
  value the procedures write has one; a name without a range is refused too), or a file of
  another robot (``load(path, robot_id=...)``, checked wherever a file is loaded).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import math
import os
import re
import tomllib
from dataclasses import dataclass, field

from firmware_py import files
from firmware_py.errors import ConfigError

SCHEMA = "firmware_py-calibration"
SCHEMA_VERSION = 1
_NAME_OK = set("abcdefghijklmnopqrstuvwxyz0123456789_-")


class CalibrationError(ConfigError):
    """A calibration file that cannot be used (base of the named errors below)."""

    def __init__(self, path, allowed: str):
        super().__init__("calibration", str(path), allowed)


class CalibrationCorrupt(CalibrationError):
    pass


class CalibrationTruncated(CalibrationError):
    pass


class CalibrationVersionError(CalibrationError):
    pass


class CalibrationImplausible(CalibrationError):
    """A value outside its physical range, or a file of another robot."""


#: The physical range of every value (section, name) -> (count, low, high, unit, why). The
#: estimate must lie in [low, high] element by element and its uncertainty in [0, high - low].
#: Defaults of the arm (drivers.can_drives, hil.imperfections): 2^18 counts per revolution,
#: rated torques 100 / 200 / 100 N m, an F/T sensor of +-1000 N / +-100 N m (the run limits).
RANGES = {
    ("encoders", "zero_offset_counts"): (3, -131072.0, 131072.0, "counts",
                                         "half a revolution of the 2^18-count encoder"),
    ("encoders", "counts_per_rad_check"): (3, 1e3, 1e7, "counts/rad", "encoder resolution"),
    ("encoders", "direction"): (3, -1.0, 1.0, "", "+1 or -1 per joint"),
    ("amplifiers", "gain"): (3, 0.5, 2.0, "", "torque constant within a factor 2 of rated"),
    ("amplifiers", "offset"): (3, -10.0, 10.0, "N m", "10 % of the smallest rated torque"),
    ("force_sensor", "bias"): (6, -1000.0, 1000.0, "N, N m", "the F/T sensor's range"),
    ("force_sensor", "noise"): (6, 0.0, 100.0, "N, N m (1 sigma)", "10 % of the range"),
    ("tool", "mass"): (1, 0.0, 20.0, "kg", "a tool the wrist can carry"),
    ("tool", "cog"): (3, -0.5, 0.5, "m", "within 0.5 m of the sensor"),
    ("payload", "mass"): (1, 0.0, 50.0, "kg", "the deployment's payload range"),
    ("payload", "link_masses"): (2, 0.1, 100.0, "kg", "links M2, M3 (nominal 15.9, 11.4 kg)"),
    ("friction", "coulomb"): (3, 0.0, 100.0, "N m", "Coulomb friction per joint"),
    ("friction", "viscous"): (3, 0.0, 100.0, "N m s/rad", "viscous friction per joint"),
    ("environment", "ke"): (1, 10.0, 1e8, "N/m", "contact stiffness"),
}
#: the robot ids ``nnctl simulate --calibration`` accepts: files of the emulated arm (the offline
#: plant has its dynamics; the seed only changes the drives' imperfections)
SIMULATED_ROBOT = re.compile(r"^emulator-(default|none)-seed-\d+$")


def check_value(section: str, name: str, estimate, uncertainty, path="calibration") -> None:
    """Raise :class:`CalibrationImplausible` unless (section, name) has a range in
    :data:`RANGES` and the estimate and uncertainty lie in it."""
    rule = RANGES.get((section, name))
    where = f"{section}.{name}"
    if rule is None:
        raise CalibrationImplausible(path, f"{where}: a known calibration value ("
                                     + ", ".join(f"{a}.{b}" for a, b in RANGES) + ")")
    n, lo, hi, unit, why = rule
    est = estimate if isinstance(estimate, list) else [estimate]
    unc = uncertainty if isinstance(uncertainty, list) else [uncertainty]
    u = f" {unit}" if unit else ""
    if len(est) != n or len(unc) != n:
        raise CalibrationImplausible(path, f"{where}: {n} value(s)")
    for x in est:
        if not (lo <= x <= hi):
            raise CalibrationImplausible(path, f"{where}: values in [{lo:g}, {hi:g}]{u} ({why}); "
                                         f"the file has {x!r}")
    for x in unc:
        if not (0.0 <= x <= hi - lo):
            raise CalibrationImplausible(path, f"{where}.uncertainty: values in [0, {hi - lo:g}]"
                                         f"{u}; the file has {x!r}")


def check_robot(cal, expected, path="calibration") -> None:
    """The file must belong to the robot ``expected`` (a robot id, or a compiled pattern)."""
    if expected is None:
        return
    ok = expected.match(cal.robot_id) if hasattr(expected, "match") else cal.robot_id == expected
    if not ok:
        want = expected.pattern if hasattr(expected, "pattern") else repr(expected)
        raise CalibrationImplausible(path, f"a calibration of robot {want} (this file is for "
                                     f"{cal.robot_id!r})")


def now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


@dataclass
class Value:
    estimate: object                     # float or list of floats
    uncertainty: object                  # same shape, >= 0
    unit: str = ""
    procedure: str = ""
    date: str = ""

    def as_list(self) -> list:
        return list(self.estimate) if isinstance(self.estimate, list) else [self.estimate]


@dataclass
class CalibrationFile:
    robot_id: str
    created: str = field(default_factory=now_utc)
    sections: dict = field(default_factory=dict)      # section -> {name -> Value}

    # ------------------------------------------------------------------------- values
    def set(self, section: str, name: str, estimate, uncertainty, unit: str = "",
            procedure: str = "", date: str | None = None) -> None:
        for part in (section, name):
            if not part or not set(part) <= _NAME_OK:
                raise ConfigError("calibration name", part, "lower-case letters, digits, _ and -")
        est, unc = _number_or_list(estimate), _number_or_list(uncertainty)
        if isinstance(est, list) != isinstance(unc, list) or (
                isinstance(est, list) and len(est) != len(unc)):
            raise ConfigError(f"{section}.{name}.uncertainty", uncertainty, "the estimate's shape")
        check_value(section, name, est, unc)      # an implausible result is never written
        self.sections.setdefault(section, {})[name] = Value(est, unc, unit, procedure,
                                                            date or now_utc())

    def get(self, section: str, name: str) -> Value | None:
        return self.sections.get(section, {}).get(name)

    # ---------------------------------------------------------------------- consumers
    def drive_calibration(self, base=None):
        """The :class:`drivers.can_drives.DriveCalibration` these values give: zero offsets from
        ``encoders`` (``counts_per_rad_check`` is a check of the data-sheet resolution, not
        consumed: its +-1 count edge uncertainty is coarser than the gear ratio), the amplifier gain folded into the rated torque
        (the driver sends 1000 tau / rated; the drive produces gain x that)."""
        from drivers.can_drives import DriveCalibration

        base = base or DriveCalibration()
        d = base.to_dict()
        v = self.get("encoders", "zero_offset_counts")
        if v is not None:
            d["zero_offset_counts"] = v.as_list()
        v = self.get("amplifiers", "gain")
        if v is not None:
            d["rated_torque"] = [r * g for r, g in zip(d["rated_torque"], v.as_list())]
        return DriveCalibration.from_dict(d)

    def torque_offset(self):
        """Amplifier offsets (N m) to subtract from the commanded torque, or None."""
        v = self.get("amplifiers", "offset")
        return None if v is None else v.as_list()

    def payload(self):
        v = self.get("payload", "mass")
        return None if v is None else float(v.estimate)

    def robot_params(self, base=None):
        """The nominal model with the identified tip payload (``payload.mass``) and friction
        (``friction.coulomb`` / ``friction.viscous``) put in: what every model-based controller
        should know once ``nnctl calibrate payload`` has run. Values the file lacks stay as in
        ``base`` (default :func:`firmware_py.model.nominal`): a file without them gives
        ``base`` itself. The identified link masses (``payload.link_masses``) are not used:
        they absorb the amplifier gain errors of an uncalibrated drive (docs/calibration.md)."""
        from firmware_py.model import nominal

        base = base if base is not None else nominal()
        v = self.get("payload", "mass")
        c = self.get("friction", "coulomb")
        w = self.get("friction", "viscous")
        return base.with_payload_friction(
            payload=None if v is None else float(v.estimate),
            coulomb=None if c is None else c.as_list(),
            viscous=None if w is None else w.as_list(),
            name=f"{base.name}+{self.robot_id}")

    def tool(self):
        """(mass kg, cog m in the sensor frame) of the tool on the F/T sensor, or None."""
        m, c = self.get("tool", "mass"), self.get("tool", "cog")
        if m is None or c is None:
            return None
        return float(m.estimate), tuple(c.as_list())

    def force_bias(self):
        """The F/T sensor's bias (6, N and N m, tare cleared), or None."""
        v = self.get("force_sensor", "bias")
        return None if v is None else v.as_list()

    # -------------------------------------------------------------------------- text
    def to_toml(self) -> str:
        body = [f'schema = "{SCHEMA}"', f"schema_version = {SCHEMA_VERSION}",
                f"robot_id = {_str(self.robot_id)}", f"created = {_str(self.created)}"]
        for sec in sorted(self.sections):
            for name in sorted(self.sections[sec]):
                v = self.sections[sec][name]
                body += ["", f"[{sec}.{name}]", f"estimate = {_num(v.estimate)}",
                         f"uncertainty = {_num(v.uncertainty)}", f"unit = {_str(v.unit)}",
                         f"procedure = {_str(v.procedure)}", f"date = {_str(v.date)}"]
        text = "\n".join(body) + "\n"
        digest = hashlib.sha256(text.encode()).hexdigest()
        return f'checksum = "sha256:{digest}"\n' + text


def _number_or_list(v):
    if isinstance(v, (list, tuple)) or hasattr(v, "tolist") and not isinstance(v, (int, float)):
        vals = [float(x) for x in (v.tolist() if hasattr(v, "tolist") else v)]
        if isinstance(vals, float):
            vals = [vals]
    else:
        vals = float(v)
    for x in (vals if isinstance(vals, list) else [vals]):
        if not math.isfinite(x):
            raise ConfigError("calibration value", v, "finite numbers")
    return vals


def _num(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"
    return repr(float(v))


def _str(s) -> str:
    s = str(s)
    if any(c in s for c in '"\\\n\r\t') or any(ord(c) < 32 for c in s):
        raise ConfigError("calibration text", s, "no quotes, backslashes or control characters")
    return f'"{s}"'


# ============================================================================ save / load
def save(cal: CalibrationFile, path, *, _before_replace=None) -> None:
    """Write ``cal`` to ``path`` atomically (:func:`firmware_py.files.atomic_write`: an O_EXCL
    temp file under an unpredictable name, fsync, os.replace, dir fsync; a symlink planted at a
    temp name is never followed). ConfigError("out") if the path cannot be written."""
    path = os.fspath(path)
    cal.created = now_utc()
    text = cal.to_toml()
    files.atomic_write(path, text, "out", what="calibration file",
                       before_replace=_before_replace)


def check_out(path) -> str:
    """``path`` can take the calibration file (checked before a procedure runs)."""
    return files.check_output(path, "out", suffixes=(".toml",), what="calibration file")


def loads(data: bytes, path="<bytes>") -> CalibrationFile:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise CalibrationCorrupt(path, "a UTF-8 TOML calibration file (bytes are not UTF-8)") from None
    first, sep, rest = text.partition("\n")
    try:
        doc = tomllib.loads(text)
    except RecursionError:
        raise CalibrationCorrupt(path, "valid TOML (nested too deeply)") from None
    except tomllib.TOMLDecodeError as exc:
        if not text.endswith("\n"):
            raise CalibrationTruncated(path, f"a complete calibration file (cut short: {exc})") from None
        raise CalibrationCorrupt(path, f"valid TOML ({exc})") from None
    if "schema_version" not in doc and "schema" not in doc:
        raise CalibrationTruncated(path, "a complete calibration file (no schema / "
                                   "schema_version: cut short or not a calibration file)")
    if doc.get("schema_version") != SCHEMA_VERSION or doc.get("schema") != SCHEMA:
        raise CalibrationVersionError(path, f'schema "{SCHEMA}" version {SCHEMA_VERSION} '
                                      f'(file: {doc.get("schema")!r} version '
                                      f'{doc.get("schema_version")!r})')
    ck = doc.get("checksum")
    if not isinstance(ck, str) or not first.startswith("checksum") or not sep:
        raise CalibrationTruncated(path, "a calibration file with its checksum first line")
    if ck != "sha256:" + hashlib.sha256(rest.encode()).hexdigest():
        raise CalibrationTruncated(path, "a calibration file whose content matches its checksum "
                                   "(cut short or edited after it was written)")
    robot_id, created = doc.get("robot_id"), doc.get("created")
    if not isinstance(robot_id, str) or not isinstance(created, str):
        raise CalibrationCorrupt(path, "robot_id and created as strings")
    cal = CalibrationFile(robot_id=robot_id, created=created)
    for sec, names in doc.items():
        if sec in ("checksum", "schema", "schema_version", "robot_id", "created"):
            continue
        if not isinstance(names, dict):
            raise CalibrationCorrupt(path, f"[{sec}.NAME] tables (got {sec} = {names!r})")
        for name, t in names.items():
            where = f"{sec}.{name}"
            if not isinstance(t, dict) or "estimate" not in t or "uncertainty" not in t:
                raise CalibrationCorrupt(path, f"{where}: a table with estimate and uncertainty")
            est, unc = t["estimate"], t["uncertainty"]
            ok = _valid_number(est) and _valid_number(unc) and (
                isinstance(est, list) == isinstance(unc, list)) and (
                not isinstance(est, list) or len(est) == len(unc))
            if ok:
                ok = all(u >= 0 for u in (unc if isinstance(unc, list) else [unc]))
            if not ok:
                raise CalibrationCorrupt(path, f"{where}: finite estimate and uncertainty >= 0 of "
                                         "the same shape")
            cal.sections.setdefault(sec, {})[name] = Value(
                [float(x) for x in est] if isinstance(est, list) else float(est),
                [float(x) for x in unc] if isinstance(unc, list) else float(unc),
                str(t.get("unit", "")), str(t.get("procedure", "")), str(t.get("date", "")))
    _check_consumers(cal, path)
    return cal


def _valid_number(v) -> bool:
    vals = v if isinstance(v, list) else [v]
    return len(vals) > 0 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                 and math.isfinite(x) for x in vals)


def _check_consumers(cal: CalibrationFile, path) -> None:
    """Every value must have its shape and physical range (:data:`RANGES`)."""
    for sec, names in cal.sections.items():
        for name, v in names.items():
            check_value(sec, name, v.estimate, v.uncertainty, path)
    d = cal.get("encoders", "direction")
    if d is not None and not all(x in (-1.0, 1.0) for x in d.as_list()):
        raise CalibrationImplausible(path, "encoders.direction: +1 or -1 per joint")


def check_drive_calibration(dc, path="calibration") -> None:
    """Physical ranges of a (JSON) drive calibration: counts per rad in [1e3, 1e7], zero offsets
    within half a revolution, rated torques in (0, 10000] N m."""
    for j in range(3):
        c, z, r = dc.counts_per_rad[j], dc.zero_offset_counts[j], dc.rated_torque[j]
        if not 1e3 <= c <= 1e7:
            raise CalibrationImplausible(path, f"counts_per_rad[{j}]: in [1000, 1e7] counts/rad "
                                         f"(the file has {c!r})")
        if abs(z) > math.pi * c:
            raise CalibrationImplausible(path, f"zero_offset_counts[{j}]: within half a revolution "
                                         f"(+-{math.pi * c:.0f} counts; the file has {z!r})")
        if not 0 < r <= 1e4:
            raise CalibrationImplausible(path, f"rated_torque[{j}]: in (0, 10000] N m (the file "
                                         f"has {r!r})")


def load(path, robot_id=None) -> CalibrationFile:
    """The calibration file at ``path``: a regular file of at most 1 MiB (a FIFO or a device
    such as /dev/zero is refused without blocking or reading it), validated (see the module);
    with ``robot_id`` (an id or a compiled pattern) it must belong to that robot
    (:class:`CalibrationImplausible` otherwise)."""
    path = os.fspath(path)
    data = files.read_bytes(path, "calibration", cap=files.TEXT_CAP, what="calibration file")
    cal = loads(data, path)
    check_robot(cal, robot_id, path)
    return cal


def load_or_new(path, robot_id: str) -> CalibrationFile:
    """The file at ``path`` to update (it must be this robot's), or a new one if there is none.
    ``path`` must be writable (:func:`check_out`): refused before any procedure runs."""
    check_out(path)
    if not os.path.lexists(path):
        return CalibrationFile(robot_id=robot_id)
    cal = load(path)
    if cal.robot_id != robot_id:
        raise ConfigError("robot_id", cal.robot_id, f"the robot being calibrated ({robot_id}); "
                          "use another --out file")
    return cal
