"""Parameter sweeps: schemes x trajectories x eta x gains x options x uncertainty seeds.

One function evaluates one point, :func:`evaluate_point`; both engines call it and nothing
else, so a sweep gives the same numbers on a local process pool (``engine="local"``) and on
a Ray cluster (``engine="ray"``); only ``wall_time`` differs.

**Identity.** A point's id (:attr:`Point.id`) is the first 16 hex digits of the SHA-256 of
its parameters as canonical JSON (scheme, trajectory, eta, K_P, K_D, options, uncertainty
seed, cycles, T; floats as their shortest round-trip repr). It does not depend on the order
of the grid, the engine, the machine or the gains' label.

**Resumable output.** Rows are appended to a CSV journal one line at a time with a single
``write`` followed by ``flush`` + ``fsync``; a re-run reads the journal, ignores (and cuts
off) a torn last line, and computes only the points whose id is not in it. For ``.parquet``
output the journal is ``FILE.parquet.partial.csv``; when every point is done the Parquet
file is written atomically from all rows and the journal removed.

**Uncertainty seeds.** Seed 0 is the thesis's plant: 10 kg tip payload, friction
5 sgn(qdot) + 8 qdot on every joint. Seed s > 0 multiplies each of the three (payload,
Coulomb, viscous) by its own factor drawn uniformly from [0.8, 1.2] (+-20 %), the draw being
``u = int(sha256("firmware_py.sweep/uncertainty/v1/<s>/<name>")[:8]) / 2**64``: the same on
every engine, machine and numpy version. The friction factors apply to all joints alike.

**Stable.** A row is stable if the run finished without a safe stop, every cycle's E_p is
finite and (with ``cycles >= 3``) E_p does not grow after the second cycle (max of cycles
3.. <= 2 x cycle 2 + 1e-9 rad^2), the rule of :mod:`lab.reproduce.search`.
"""
from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import logging
import math
import multiprocessing
import os
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field

from firmware_py.errors import ConfigError, check_period

SCHEMA = 1
MAX_POINTS = 100_000      # one sweep's points (split a larger one: every --out is resumable)

#: Output columns, in file order. ``E_*1`` is the first cycle, ``E_*2`` the second.
COLUMNS = ["point_id", "scheme", "trajectory", "eta", "kp", "kd", "gains", "options", "seed",
           "payload", "coulomb", "viscous", "cycles", "T",
           "E_p1", "E_v1", "E_c1", "E_p2", "E_v2", "E_c2", "stable", "safe_stop", "error",
           "wall_time"]
_STR = {"point_id", "scheme", "trajectory", "gains", "options", "safe_stop", "error"}
_INT = {"seed", "cycles"}
_BOOL = {"stable"}
_NULLABLE = {"eta"}

UNCERTAINTY_SPREAD = 0.20
THESIS_PLANT = (10.0, 5.0, 8.0)   # payload (kg), Coulomb (N m), viscous (N m s/rad)


# -- points -------------------------------------------------------------------------------------
def _canon(v):
    """Normalize an option value so equal settings hash equally (1 == 1.0 stays distinct)."""
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, int):
        return int(v)
    if isinstance(v, float):
        return float(v)
    raise ConfigError("option", v, "a number, a string or true/false")


@dataclass(frozen=True)
class Point:
    """One simulation of the sweep. ``eta=None``: the scheme's default (or a scheme without
    one). ``options``: further controller options as sorted (name, value) pairs (``seed``
    there is the *weight* seed of ``init=uniform``, not the uncertainty seed)."""

    scheme: str
    trajectory: str
    eta: float | None
    kp: float
    kd: float
    seed: int = 0
    cycles: int = 2
    T: float = 0.005
    options: tuple = ()
    gains: str = field(default="", compare=False)   # label only, not part of the identity

    def identity(self) -> dict:
        return {"v": SCHEMA, "scheme": self.scheme, "trajectory": self.trajectory,
                "eta": None if self.eta is None else float(self.eta),
                "kp": float(self.kp), "kd": float(self.kd), "seed": int(self.seed),
                "cycles": int(self.cycles), "T": float(self.T),
                "options": {k: _canon(v) for k, v in self.options}}

    @property
    def id(self) -> str:
        text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"),
                          allow_nan=False)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def controller_options(self) -> dict:
        opts = dict(self.options)
        if self.eta is not None:
            opts["eta"] = float(self.eta)
        return opts


def _unit(seed: int, name: str) -> float:
    # the key keeps the module's old name: the draws (and every published sweep) stay the same
    h = hashlib.sha256(f"firmware_py.sweep/uncertainty/v1/{seed}/{name}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0 ** 64


def uncertainty(seed: int) -> tuple[float, float, float]:
    """(payload kg, Coulomb N m, viscous N m s/rad) of uncertainty seed ``seed``.

    0: the thesis's plant (10, 5, 8). s > 0: each value times U[0.8, 1.2], seeded by s.
    """
    if int(seed) != seed or seed < 0:
        raise ConfigError("seed", seed, "an integer >= 0")
    if seed == 0:
        return THESIS_PLANT
    lo, hi = 1.0 - UNCERTAINTY_SPREAD, 1.0 + UNCERTAINTY_SPREAD
    return tuple(v * (lo + (hi - lo) * _unit(int(seed), name))
                 for v, name in zip(THESIS_PLANT, ("payload", "coulomb", "viscous")))


def _stable(result: dict, cycles: int) -> bool:
    cyc = result["cycles"]
    if "safe_stop" in result or len(cyc) != cycles:
        return False
    if not all(math.isfinite(c["E_p"]) for c in cyc):
        return False
    if cycles >= 3:
        return max(c["E_p"] for c in cyc[2:]) <= 2.0 * cyc[1]["E_p"] + 1e-9
    return True


def evaluate_point(point: Point) -> dict:
    """Run one point; return its output row (every key of :data:`COLUMNS`).

    The only function the engines run. An exception inside the simulation becomes a row
    with ``error`` set and ``stable`` false (so a sweep is not blocked by one bad point).
    """
    from firmware_py.controllers import Gains
    from lab.simulate import simulate

    t0 = time.perf_counter()
    payload, coulomb, viscous = uncertainty(point.seed)
    row = {"point_id": point.id, "scheme": point.scheme, "trajectory": point.trajectory,
           "eta": point.eta, "kp": float(point.kp), "kd": float(point.kd),
           "gains": point.gains,
           "options": json.dumps(dict(point.options), sort_keys=True, separators=(",", ":")),
           "seed": int(point.seed), "payload": payload, "coulomb": coulomb,
           "viscous": viscous, "cycles": int(point.cycles), "T": float(point.T),
           "safe_stop": "", "error": ""}
    nan = math.nan
    quiet = logging.getLogger("firmware_py")      # safe stops go to the row, not the log
    level = quiet.level
    try:
        quiet.setLevel(logging.CRITICAL)
        try:
            r = simulate(point.scheme, point.trajectory, gains=Gains.of(point.kp, point.kd),
                         cycles=point.cycles, T=point.T, uncertainty=True,
                         friction=(coulomb, viscous), payload=payload,
                         options=point.controller_options())
        finally:
            quiet.setLevel(level)
    except Exception as exc:  # recorded, not raised: see the docstring
        last = traceback.extract_tb(exc.__traceback__)[-1]
        row.update({f"E_{m}{c}": nan for m in "pvc" for c in "12"})
        row.update(stable=False, error=_one_line(f"{type(exc).__name__}: {exc} "
                                                 f"({os.path.basename(last.filename)}:"
                                                 f"{last.lineno})"))
    else:
        cyc = r["cycles"]
        for c in (1, 2):
            e = cyc[c - 1] if len(cyc) >= c else {}
            for m in "pvc":
                row[f"E_{m}{c}"] = float(e.get(f"E_{m}", math.inf))
        if row["eta"] is None:
            row["eta"] = r.get("diagnostics", {}).get("eta")
        row["stable"] = _stable(r, point.cycles)
        row["safe_stop"] = _one_line(r.get("safe_stop", ""))
    row["wall_time"] = time.perf_counter() - t0
    return {k: row[k] for k in COLUMNS}


def _one_line(text) -> str:
    return " ".join(str(text).split())


# -- the grid -----------------------------------------------------------------------------------
def gain_family(name: str, factors=None) -> list[tuple[str, float, float]]:
    """[(label, kp, kd)] of a gain family of :data:`lab.reproduce.joint.FAMILIES`."""
    from lab.reproduce.joint import FAMILIES

    if name not in FAMILIES:
        raise ConfigError("gain-family", name, "one of " + ", ".join(FAMILIES))
    pts = FAMILIES[name]
    have = [a for a, _ in pts]
    if factors is not None:
        bad = [a for a in factors if a not in have]
        if bad:
            raise ConfigError("factors", ",".join(map(str, bad)),
                              f"gain factors A of {name}: " + ",".join(map(str, have)))
        pts = [(a, g) for a, g in pts if a in factors]
    return [(f"{name} A={a}", float(kp), float(kd)) for a, (kp, kd) in pts]


def gain_preset(name: str) -> tuple[str, float, float]:
    from firmware_py.controllers import GAIN_PRESETS

    if name not in GAIN_PRESETS:
        raise ConfigError("gains", name, "one of " + ", ".join(GAIN_PRESETS))
    kp, kd = GAIN_PRESETS[name]
    return (name, float(kp), float(kd))


@dataclass
class SweepSpec:
    """The axes of a sweep; :meth:`points` is their product (in this nesting order:
    scheme, trajectory, gains, options, eta, seed).

    ``gains``: [(label, kp, kd)] or None (each scheme's chapter default: ch4 for Ch. 4
    schemes, high for Ch. 5). ``etas``: [eta] or [None] (scheme default).
    ``option_axes``: [(name, [values])], e.g. [("hidden", [1, 2, 3])].
    """

    schemes: list
    trajectories: list = field(default_factory=lambda: ["circle"])
    etas: list = field(default_factory=lambda: [None])
    gains: list | None = None
    seeds: list = field(default_factory=lambda: [0])
    option_axes: list = field(default_factory=list)
    cycles: int = 2
    T: float = 0.005

    def validate(self) -> None:
        from firmware_py.controllers import CONTROLLERS
        from firmware_py.trajectories import TRAJECTORIES

        if not self.schemes:
            raise ConfigError("schemes", "", "one or more of " + ", ".join(sorted(CONTROLLERS)))
        for s in self.schemes:
            if s not in CONTROLLERS:
                raise ConfigError("schemes", s, "joint schemes: " + ", ".join(sorted(CONTROLLERS)))
        for t in self.trajectories:
            if t not in TRAJECTORIES:
                raise ConfigError("trajectory", t, "one of " + ", ".join(TRAJECTORIES))
        for e in self.etas:
            if e is not None and not (isinstance(e, (int, float)) and math.isfinite(e) and e > 0):
                raise ConfigError("eta", e, "finite numbers > 0")
        for s in self.seeds:
            if not isinstance(s, int) or s < 0:
                raise ConfigError("seeds", s, "integers >= 0")
        if isinstance(self.cycles, bool) or not isinstance(self.cycles, int) or self.cycles < 2 \
                or self.cycles > 1000:
            raise ConfigError("cycles", self.cycles, "an integer in [2, 1000] (cycle 2 is the "
                              "score)")
        check_period("T", self.T)
        for name, values in self.option_axes:
            if name == "eta":
                raise ConfigError("option", name, "an option other than eta (use --eta)")
            if not values:
                raise ConfigError("option", name, "one or more values")
        n = self.size()
        if n > MAX_POINTS:      # before anything is enumerated or run
            raise ConfigError("sweep", f"{n:.3g} points", f"at most {MAX_POINTS} points (split "
                              "the sweep; each --out file is resumable)")
        self._check_controllers()

    def size(self) -> int:
        """The number of points before duplicates are removed (the product of the axes)."""
        n = len(self.schemes) * len(self.trajectories) * len(self.etas) * len(self.seeds)
        for _, values in self.option_axes:
            n *= len(values)
        return n * max((len(self._gains_for(s)) for s in self.schemes), default=1)

    def _check_controllers(self) -> None:
        """Build each scheme once per option combination: a bad option fails before the run."""
        from firmware_py import controllers as ctl
        from firmware_py.model import RobotModel, nominal

        model = RobotModel(nominal())
        combos = self._option_combos()
        etas = [e for e in self.etas if e is not None][:1] or [None]
        for s in self.schemes:
            label, kp, kd = self._gains_for(s)[0]
            for opts in combos:
                o = dict(opts)
                if etas[0] is not None:
                    o["eta"] = etas[0]
                try:
                    ctl.make(s, model, ctl.Gains.of(kp, kd), self.T, **o)
                except TypeError as exc:
                    name = str(exc).split("unexpected keyword argument ")[-1].strip("'\"")
                    raise ConfigError("option", name, f"an option that '{s}' takes") from None

    def _option_combos(self) -> list[tuple]:
        names = [n for n, _ in self.option_axes]
        return [tuple(sorted(zip(names, vals)))
                for vals in itertools.product(*[v for _, v in self.option_axes])]

    def _gains_for(self, scheme: str):
        if self.gains is not None:
            return self.gains
        from firmware_py.controllers import CONTROLLERS
        from firmware_py.system.setup import default_gains

        return [gain_preset(default_gains(CONTROLLERS[scheme][1]))]

    def points(self) -> list[Point]:
        """Every point once (a repeated setting, e.g. the same gains twice, counts once)."""
        out, seen = [], set()
        for s in self.schemes:
            for tr in self.trajectories:
                for label, kp, kd in self._gains_for(s):
                    for opts in self._option_combos():
                        for eta in self.etas:
                            for seed in self.seeds:
                                p = Point(s, tr, None if eta is None else float(eta), kp, kd,
                                          int(seed), int(self.cycles), float(self.T), opts,
                                          label)
                                if p.id not in seen:
                                    seen.add(p.id)
                                    out.append(p)
        return out


def round_grid(values) -> list[float]:
    """Grid values rounded to 12 significant digits, so a point's id does not depend on the
    last bit of a platform's ``pow``."""
    return [float(f"{v:.12g}") for v in values]


def eta_grid(lo: float, hi: float, per_decade: int) -> list[float]:
    from lab.reproduce.search import log_grid

    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise ConfigError("eta-grid", f"{lo}:{hi}", "lo:hi:per-decade with 0 < lo <= hi")
    if not 1 <= per_decade <= 1000:
        raise ConfigError("eta-grid", per_decade, "per-decade in [1, 1000]")
    if math.log10(hi / lo) * per_decade > MAX_POINTS:
        raise ConfigError("eta-grid", f"{lo}:{hi}:{per_decade}", f"at most {MAX_POINTS} etas")
    if lo == hi:
        return [float(lo)]
    return round_grid(log_grid(lo, hi, per_decade))


#: ``--grid`` presets: the grids behind the thesis's figures (keys as for :class:`SweepSpec`;
#: ``gain_family`` is expanded by :func:`preset`).
PRESETS = {
    "fig-4.12": {"about": "errors vs hidden neurons n_H = 1..10 (eta 0.01, alpha 0.9), "
                          "w(0) = 0 and uniform +-0.5 (weight seed 0); nn-ff, nn-fb on the "
                          "three trajectories",
                 "schemes": ["nn-ff", "nn-fb"],
                 "trajectories": ["rectangular", "circle", "composite"], "etas": [0.01],
                 "option_axes": [("hidden", list(range(1, 11))), ("init", ["zero", "uniform"]),
                                 ("seed", [0])]},
    "fig-4.13": {"about": "errors vs update rate eta (alpha 0.9, n_H 6, w(0) = 0); nn-ff, "
                          "nn-fb on the three trajectories",
                 "schemes": ["nn-ff", "nn-fb"],
                 "trajectories": ["rectangular", "circle", "composite"],
                 "etas": [0.001, 0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05]},
    "fig-5.10": {"about": "RCT I and FEL I on the circle over eta 1e-6..1e-1 (3 per decade) "
                          "for the gain family K_P = 25 A^2, K_D = 10 A, A = 1..5",
                 "schemes": ["rct1", "fel1"], "trajectories": ["circle"],
                 "eta_grid": (1e-6, 1e-1, 3), "gain_family": "fig5.10"},
    "fig-5.16": {"about": "RCT I and FEL I on the circle over eta 1e-6..1e-1 (3 per decade) "
                          "for the gain family K_P = 50 A, K_D = 20 A, A = 1..10",
                 "schemes": ["rct1", "fel1"], "trajectories": ["circle"],
                 "eta_grid": (1e-6, 1e-1, 3), "gain_family": "fig5.16"},
}


def preset(name: str) -> dict:
    """The :class:`SweepSpec` keyword arguments of a ``--grid`` preset."""
    if name not in PRESETS:
        raise ConfigError("grid", name, "one of " + ", ".join(PRESETS))
    p = dict(PRESETS[name])
    p.pop("about")
    if "eta_grid" in p:
        p["etas"] = eta_grid(*p.pop("eta_grid"))
    if "gain_family" in p:
        p["gains"] = gain_family(p.pop("gain_family"))
    return p


# -- the output file ----------------------------------------------------------------------------
def _fmt(col, v) -> str:
    if v is None:
        return ""
    if col in _BOOL:
        return "true" if v else "false"
    if col in _INT:
        return str(int(v))
    if col in _STR:
        return _one_line(v)
    return repr(float(v))


def _parse(col, s: str):
    if col in _STR:
        return s
    if col in _NULLABLE and s == "":
        return None
    if col in _BOOL:
        if s not in ("true", "false"):
            raise ValueError(s)
        return s == "true"
    if col in _INT:
        return int(s)
    return float(s)


def encode_row(row: dict) -> str:
    """One CSV line (with its newline) of a row; strings never contain a newline."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([_fmt(c, row.get(c)) for c in COLUMNS])
    return buf.getvalue()


HEADER = ",".join(COLUMNS) + "\n"


class Journal:
    """The CSV file rows are appended to; opened for one sweep at a time (``flock``)."""

    def __init__(self, path: str):
        self.path = path
        self.fd = None
        self.skipped = 0       # complete lines that did not parse (reported, then ignored)
        self.torn = False      # a torn last line was found and cut off

    def open(self) -> list[dict]:
        """Lock and read the journal (creating it with its header); return its rows."""
        import fcntl

        import stat

        from firmware_py import files

        try:
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        except OSError as exc:
            raise ConfigError("out", self.path, f"a writable file ({exc.strerror})") from None
        files.check_output(self.path, "out", what="sweep file")   # no directory, FIFO, device
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_NONBLOCK
                         | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise ConfigError("out", self.path, f"a writable file ({exc.strerror})") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise ConfigError("out", self.path, "a regular file")
        os.set_blocking(fd, True)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ConfigError("out", self.path, "a file no other running sweep writes "
                              "(it is locked by another nnctl sweep)") from None
        self.fd = fd
        try:
            data = files.read_bytes(self.path, "out", cap=files.LOG_CAP, what="sweep file")
        except ConfigError:
            self.close()
            raise
        end = data.rfind(b"\n") + 1
        if end < len(data):                   # torn last line: cut it off before appending
            self.torn = True
            os.ftruncate(fd, end)
            os.fsync(fd)
            data = data[:end]
        if not data:
            self._write(HEADER)
            return []
        lines = data.decode("utf-8", errors="replace").splitlines()
        if lines[0] + "\n" != HEADER:
            self.close()
            raise ConfigError("out", self.path, "a sweep file with the columns "
                              + ",".join(COLUMNS) + " (or a new file)")
        rows = []
        for rec in csv.reader(lines[1:]):
            try:
                if len(rec) != len(COLUMNS):
                    raise ValueError(len(rec))
                rows.append({c: _parse(c, s) for c, s in zip(COLUMNS, rec)})
            except ValueError:
                self.skipped += 1
        return rows

    def _write(self, text: str) -> None:
        b = text.encode()
        n = os.write(self.fd, b)
        while n < len(b):               # a regular file takes it whole; be safe anyway
            n += os.write(self.fd, b[n:])
        os.fsync(self.fd)

    def append(self, row: dict) -> None:
        self._write(encode_row(row))

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _require_pyarrow(path):
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        raise ConfigError("out", path, "a .csv file (writing .parquet needs pyarrow: "
                          "pip install pyarrow)") from None


def _arrow_schema():
    import pyarrow as pa

    def typ(c):
        if c in _STR:
            return pa.string()
        if c in _INT:
            return pa.int64()
        if c in _BOOL:
            return pa.bool_()
        return pa.float64()

    return pa.schema([(c, typ(c)) for c in COLUMNS])


def write_parquet(rows, path: str) -> None:
    """Write ``rows`` atomically (temp file in the same folder, fsync, rename)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    import tempfile

    table = pa.Table.from_pylist([{c: r.get(c) for c in COLUMNS} for r in rows],
                                 schema=_arrow_schema())
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".parquet.tmp")
    os.close(fd)
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def read_results(path: str) -> list[dict]:
    """Rows of a sweep output (.csv, or .parquet plus its unfinished journal, if any)."""
    if path.endswith(".parquet"):
        rows = []
        if os.path.exists(path):
            _require_pyarrow(path)
            rows = _read_parquet(path)
        journal = path + ".partial.csv"
        if os.path.exists(journal):
            rows += _read_csv(journal)
        return _dedupe(rows)
    return _dedupe(_read_csv(path))


def _read_parquet(path):
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as exc:
        raise ConfigError("out", path, f"a Parquet sweep file ({type(exc).__name__})") from None
    if table.column_names != COLUMNS:
        raise ConfigError("out", path, "a sweep file with the columns " + ",".join(COLUMNS)
                          + " (or a new file)")
    return table.to_pylist()


def _read_csv(path):
    from firmware_py import files

    data = files.read_bytes(path, "out", cap=files.LOG_CAP, what="sweep file").decode(
        "utf-8", errors="replace").replace("\r\n", "\n")
    end = data.rfind("\n") + 1
    lines = data[:end].splitlines()
    if not lines or lines[0] + "\n" != HEADER:
        raise ConfigError("out", path, "a sweep file with the columns " + ",".join(COLUMNS))
    out = []
    for rec in csv.reader(lines[1:]):
        try:
            if len(rec) == len(COLUMNS):
                out.append({c: _parse(c, s) for c, s in zip(COLUMNS, rec)})
        except ValueError:
            pass
    return out


def _dedupe(rows):
    seen, out = set(), []
    for r in rows:
        if r["point_id"] not in seen:
            seen.add(r["point_id"])
            out.append(r)
    return out


# -- engines ------------------------------------------------------------------------------------
def _run_local(points, workers, on_row):
    if workers <= 1 or len(points) <= 1:
        for p in points:
            on_row(evaluate_point(p))
        return
    # forkserver: workers fork from a clean server process, never from this one (which may
    # hold threads, e.g. a Ray client's); the server has the simulation imported once.
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["lab.sweep", "lab.simulate"])
    ex = ProcessPoolExecutor(max_workers=min(workers, len(points)), mp_context=ctx)
    try:
        futures = [ex.submit(evaluate_point, p) for p in points]
        for f in as_completed(futures):
            on_row(f.result())
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def _run_ray(points, workers, on_row, address=None, ship_code=False):
    if not address:
        # a local single-node instance: keep Ray on the loopback address (read at import)
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise ConfigError("engine", "ray", "local, or ray after 'pip install ray'") from None
    started = False
    if not ray.is_initialized():
        kw = {"include_dashboard": False, "log_to_driver": False,
              "address": address or "local"}
        if not address and workers:
            kw["num_cpus"] = workers
        if ship_code:
            import drivers
            import firmware_py
            import hil

            kw["runtime_env"] = {"py_modules": [firmware_py, hil, drivers]}
        ray.init(**kw)
        started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=2)(evaluate_point)
        pending = [task.remote(p) for p in points]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                if pending:     # and whatever else is ready, without waiting
                    more, pending = ray.wait(pending, num_returns=len(pending), timeout=0)
                    done += more
                for ref in done:
                    on_row(ray.get(ref))
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()


ENGINES = ("local", "ray")


class Progress:
    """``[#####.....]  12/40 points  0:31 left`` on stderr, redrawn in place; only on a tty.

    :func:`run_sweep` calls :meth:`start` with the number of points still to run."""

    def __init__(self, total: int = 0, stream=None, enabled: bool | None = None):
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.total, self.done, self.t0, self.last = total, 0, time.monotonic(), 0.0

    def start(self, total: int, reused: int = 0) -> None:
        self.total, self.done, self.t0 = total, 0, time.monotonic()
        if self.enabled and reused:
            self.stream.write(f"{reused} points already in the output, {total} to run\n")

    def __call__(self, row=None):
        self.done += 1
        now = time.monotonic()
        if self.enabled and self.total and (now - self.last > 0.1 or self.done == self.total):
            self.last = now
            frac = self.done / self.total
            bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
            left = (now - self.t0) / self.done * (self.total - self.done)
            self.stream.write(f"\r[{bar}] {self.done}/{self.total} points  "
                              f"{int(left // 60)}:{int(left % 60):02d} left ")
            self.stream.flush()

    def close(self):
        if self.enabled and self.done:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class SweepResult:
    rows: list            # one row per point of the sweep, in grid order
    computed: int         # points run now
    reused: int           # points found in the output file
    wall_time: float      # seconds for this call
    out: str
    notes: list = field(default_factory=list)


def run_sweep(spec_or_points, out: str, *, engine: str = "local", workers: int | None = None,
              ray_address: str | None = None, ray_ship_code: bool = False,
              progress=None) -> SweepResult:
    """Run every point not yet in ``out`` and append its row; return all rows of the sweep.

    ``spec_or_points``: a :class:`SweepSpec` (validated here) or a list of :class:`Point`.
    ``out``: ``*.csv`` or ``*.parquet`` (needs pyarrow). ``engine``: ``local`` (process pool
    of ``workers``, default the CPU count; 1 = in this process) or ``ray`` (connects to a
    running Ray if ``ray.init`` was called, else starts one, or joins ``ray_address``).
    ``progress``: called once per finished point with its row.
    """
    t0 = time.monotonic()
    if isinstance(spec_or_points, SweepSpec):
        spec_or_points.validate()
        points = spec_or_points.points()
    else:
        points = list(spec_or_points)
    if engine not in ENGINES:
        raise ConfigError("engine", engine, "one of " + ", ".join(ENGINES))
    if workers is not None and (int(workers) != workers or workers < 1):
        raise ConfigError("workers", workers, "an integer >= 1")
    if not (out.endswith(".csv") or out.endswith(".parquet")):
        raise ConfigError("out", out, "a file name ending in .csv or .parquet")
    parquet = out.endswith(".parquet")
    if parquet:
        _require_pyarrow(out)
    journal = Journal(out + ".partial.csv" if parquet else out)
    old = journal.open()
    journal_rows = len(old)
    notes = []
    try:
        if parquet and os.path.exists(out):
            old = _read_parquet(out) + old
        if journal.torn:
            notes.append(f"{journal.path}: a torn last line was ignored")
        if journal.skipped:
            notes.append(f"{journal.path}: {journal.skipped} unreadable line(s) ignored")
        by_id = {}
        for r in old:
            by_id.setdefault(r["point_id"], r)
        todo = [p for p in points if p.id not in by_id]
        reused = len(points) - len(todo)
        if progress is not None and hasattr(progress, "start"):
            progress.start(len(todo), reused)

        def on_row(row):
            journal.append(row)
            by_id.setdefault(row["point_id"], row)
            if progress:
                progress(row)

        if todo:
            if engine == "local":
                _run_local(todo, workers or os.cpu_count() or 1, on_row)
            else:
                _run_ray(todo, workers, on_row, ray_address, ray_ship_code)
        if parquet and (todo or journal_rows or not os.path.exists(out)):
            write_parquet(_dedupe(list(by_id.values())), out)
    finally:
        journal.close()
    if parquet:
        os.unlink(journal.path)
    rows = [by_id[p.id] for p in points]
    return SweepResult(rows, len(todo), reused, time.monotonic() - t0, out, notes)


# -- summary and plot ---------------------------------------------------------------------------
def _group_key(r, x):
    opts = json.loads(r["options"]) if r["options"] else {}
    parts = [r["scheme"]]
    if x != "gains":
        parts.append(r["gains"] or f"kp{r['kp']:g}-kd{r['kd']:g}")
    if x != "eta" and r["eta"] is not None:
        parts.append(f"eta={r['eta']:g}")
    parts += [f"{k}={v}" for k, v in sorted(opts.items()) if k != x]
    return " ".join(parts)


def _x_axis(rows):
    """The axis the plot runs along: eta if it varies, else the gains, else an option."""
    def distinct(f):
        return len({f(r) for r in rows})

    if distinct(lambda r: r["eta"]) > 1:
        return "eta"
    if distinct(lambda r: (r["kp"], r["kd"])) > 1:
        return "gains"
    opts = [json.loads(r["options"]) for r in rows]
    for k in sorted({k for o in opts for k in o}):
        vals = {o.get(k) for o in opts}
        if len(vals) > 1 and all(isinstance(v, (int, float)) for v in vals):
            return k
    return "eta"


def _x_value(r, x):
    if x == "eta":
        return r["eta"] if r["eta"] is not None else math.nan
    if x == "gains":
        return r["kp"]
    return json.loads(r["options"]).get(x, math.nan)


def plot_sweep(rows, path: str, title: str = "") -> None:
    """E_p and E_c of the second cycle along the sweep's varying axis, one panel column per
    trajectory, one line per scheme x the other settings; over seeds: median, min-max band.
    Unstable points are drawn hollow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from lab.plots import _atomic_savefig

    x = _x_axis(rows)
    trajs = list(dict.fromkeys(r["trajectory"] for r in rows))
    fig, axes = plt.subplots(2, len(trajs), figsize=(4.6 * len(trajs) + 1.5, 6.4),
                             squeeze=False)
    for j, tr in enumerate(trajs):
        sel = [r for r in rows if r["trajectory"] == tr]
        groups = {}
        for r in sel:
            groups.setdefault(_group_key(r, x), []).append(r)
        for i, metric in enumerate(("E_p2", "E_c2")):
            ax = axes[i, j]
            for label, rs in groups.items():
                xs = sorted({_x_value(r, x) for r in rs})
                med, lo, hi, ok = [], [], [], []
                for xv in xs:
                    at = [r for r in rs if _x_value(r, x) == xv]
                    ys = [r[metric] for r in at if math.isfinite(r[metric])]
                    med.append(float(np.median(ys)) if ys else np.nan)
                    lo.append(min(ys) if ys else np.nan)
                    hi.append(max(ys) if ys else np.nan)
                    ok.append(all(r["stable"] for r in at))
                line, = ax.plot(xs, med, "-", label=label)
                c = line.get_color()
                ax.scatter([a for a, s in zip(xs, ok) if s], [m for m, s in zip(med, ok) if s],
                           color=c, s=18, zorder=3)
                ax.scatter([a for a, s in zip(xs, ok) if not s],
                           [m for m, s in zip(med, ok) if not s], facecolors="none",
                           edgecolors=c, s=24, zorder=3)
                if any(a != b for a, b in zip(lo, hi)):
                    ax.fill_between(xs, lo, hi, color=c, alpha=0.15, linewidth=0)
            ax.set_yscale("log")
            if x in ("eta", "gains"):
                ax.set_xscale("log")
            ax.set_xlabel({"eta": "eta", "gains": "K_P"}.get(x, x))
            ax.set_ylabel(("E_p (rad^2)" if metric == "E_p2" else "E_c (m^2)")
                          + ", second cycle")
            ax.set_title(tr, fontsize=9)
            ax.grid(True, alpha=0.3)
            if i == 0 and j == len(trajs) - 1 and len(groups) <= 24:
                ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    seeds = sorted({r["seed"] for r in rows})
    fig.suptitle((title + "  " if title else "") + f"uncertainty seeds {seeds}"
                 + ("  (median, min-max band)" if len(seeds) > 1 else "")
                 + "; hollow = unstable", fontsize=9)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


def best_rows(rows) -> list[dict]:
    """Per scheme x trajectory x gains x options: the eta with the lowest median second-cycle
    E_p over seeds among etas stable on every seed (the summary ``nnctl sweep`` prints)."""
    import numpy as np

    groups = {}
    for r in rows:
        key = (r["scheme"], r["trajectory"], r["gains"] or f"kp{r['kp']:g}-kd{r['kd']:g}",
               r["options"])
        groups.setdefault(key, {}).setdefault(r["eta"], []).append(r)
    out = []
    for (scheme, tr, gains, opts), by_eta in groups.items():
        cand = [(float(np.median([r["E_p2"] for r in rs])), eta, rs) for eta, rs in by_eta.items()
                if all(r["stable"] for r in rs)]
        best = min(cand, key=lambda c: c[0]) if cand else None
        out.append({"scheme": scheme, "trajectory": tr, "gains": gains, "options": opts,
                    "n_eta": len(by_eta), "n_stable": len(cand),
                    "eta": None if best is None else best[1],
                    "E_p2": None if best is None else best[0],
                    "E_c2": None if best is None else float(np.median([r["E_c2"]
                                                                      for r in best[2]]))})
    return out
