"""Per-cycle telemetry: a preallocated record ring the loop fills, a thread that writes it out.

The loop calls :meth:`Telemetry.record` once per cycle (every ``decimation`` cycles): one
compiled call copies the cycle's record straight into the next slot of a
:class:`~firmware_py.rt.ring.RingBuffer` in ``mode="spsc"``. It never blocks and never allocates:
when the ring is full the *new* record is dropped and counted (``dropped``), the loop carries on.
A non-real-time :class:`TelemetryWriter` thread drains the ring every ``period`` seconds into one
or more sinks:

* :class:`CsvSink`: a CSV PlotJuggler opens as is: first column ``t`` in seconds (the cycle's
  deadline time k T: strictly increasing, overrun skip-ahead only widens the step), unique
  column names, one header row, every record complete.
* :class:`McapSink`: an MCAP file (Foxglove): one JSON message per record on ``/telemetry``
  with a JSON Schema; log time = start epoch + t.

Record columns (:func:`columns`, n joints: 3 for the thesis's arm): t, cycle, q_1..n, qdot_1..n,
q_d_1..n, qdot_d_1..n, tau_1..n (sent), tau_raw_1..n (controller output before the safety layer), f_e_x/y/z (measured force),
f_d_x/y/z (desired), nn_1..n (network output, if any), t_read_us, t_update_us, t_write_us,
t_cycle_us (the cycle's work), latency_us (wake-up latency), missed (cycles skipped before the
next one), safety_flags (bit set of :class:`firmware_py.safety.Reason`), seq (encoder sequence).

:func:`read_log` reads either format back into {column: array}, also from a killed run (an
MCAP without its footer is read with the stream reader up to the last complete chunk; a CSV
without its last line's newline loses that line only).

Nothing lost silently, and never at the loop's expense: a sink that fails (disk full, file
system read-only) is closed and dropped by the writer thread, the others go on; the loop never
sees it. :meth:`Telemetry.status` says whether the log is complete (``telemetry_complete``) and
if not why (``telemetry_error``): a failed sink, records dropped because the ring was full, or a
writer thread that did not finish. The MCAP writer closes a chunk at every drain (every
``period``, 50 ms) and at most every ``McapSink.CHUNK`` bytes, and flushes it to the OS: a
SIGKILL loses at most the last drain period.
"""
from __future__ import annotations

import io
import json
import logging
import threading
import time

import numpy as np

from firmware_py import files
from firmware_py.errors import ConfigError
from firmware_py.rt.ring import RingBuffer
from firmware_py.rt.ringpush import _gil_jit, storage

log = logging.getLogger("firmware_py.telemetry")

TIMING = ("t_read_us", "t_update_us", "t_write_us", "t_cycle_us", "latency_us")
JOINT_GROUPS = ("q", "qdot", "q_d", "qdot_d", "tau", "tau_raw")


def groups(joints: int = 3) -> tuple:
    """The vector column groups of an arm of ``joints`` joints: (group, (column, ...))."""
    out = tuple((g, tuple(f"{g}_{i + 1}" for i in range(joints))) for g in JOINT_GROUPS)
    return out + (("f_e", ("f_e_x", "f_e_y", "f_e_z")), ("f_d", ("f_d_x", "f_d_y", "f_d_z")))


GROUPS = groups(3)
INTEGER_COLUMNS = ("cycle", "missed", "safety_flags", "seq")


def _groups_of(cols) -> tuple:
    """The groups of a column list (its joint count from the tau_raw_* columns)."""
    return groups(max(1, sum(1 for c in cols if c.startswith("tau_raw_"))))


def columns(n_nn: int = 0, joints: int = 3) -> list:
    """Record columns: t, cycle, q_1..n, qdot_1..n, q_d_1..n, qdot_d_1..n, tau_1..n,
    tau_raw_1..n, f_e_x/y/z, f_d_x/y/z, nn_1.., timing, missed, safety_flags, seq."""
    cols = ["t", "cycle"]
    for _, names in groups(joints):
        cols.extend(names)
    cols.extend(f"nn_{i + 1}" for i in range(n_nn))
    cols.extend(TIMING)
    cols.extend(("missed", "safety_flags", "seq"))
    assert len(cols) == len(set(cols))
    return cols


@_gil_jit
def record_kernel(buf, ctr, t, k, q, qd, rq, rqd, tau, tau_raw, fe, fd, nn, tm, missed, flags,
                  seq):
    """Copy one record into the next free slot of the spsc ring (buf, ctr); False = dropped."""
    cap = buf.shape[0]
    w = ctr[0]
    if w - ctr[1] >= cap:
        ctr[2] += 1
        return False
    s = w % cap
    buf[s, 0] = t
    buf[s, 1] = k
    n = q.shape[0]
    for i in range(n):
        buf[s, 2 + i] = q[i]
        buf[s, 2 + n + i] = qd[i]
        buf[s, 2 + 2 * n + i] = rq[i]
        buf[s, 2 + 3 * n + i] = rqd[i]
        buf[s, 2 + 4 * n + i] = tau[i]
        buf[s, 2 + 5 * n + i] = tau_raw[i]
    o = 2 + 6 * n
    for i in range(3):
        buf[s, o + i] = fe[i]
        buf[s, o + 3 + i] = fd[i]
    o += 6
    for i in range(nn.shape[0]):
        buf[s, o + i] = nn[i]
    o += nn.shape[0]
    for i in range(5):
        buf[s, o + i] = tm[i]
    buf[s, o + 5] = missed
    buf[s, o + 6] = flags
    buf[s, o + 7] = seq
    ctr[0] = w + 1
    return True


class Telemetry:
    """The loop side: a typed record ring (``capacity`` records of ``len(columns)`` float64)."""

    def __init__(self, n_nn: int = 0, capacity: int = 8192, decimation: int = 1,
                 joints: int = 3):
        if isinstance(decimation, bool) or int(decimation) != decimation or decimation < 1:
            raise ConfigError("decimation", decimation, "an integer >= 1")
        self.joints = int(joints)
        self.columns = columns(int(n_nn), self.joints)
        self.n_nn = int(n_nn)
        self.width = len(self.columns)
        self.ring = RingBuffer(int(capacity), self.width, mode="spsc")
        self._buf, self._ctr = storage(self.ring)
        self.decimation = float(decimation)
        self._phase = 0.0
        self._nn = np.zeros(self.n_nn, np.float32)
        self.writer: TelemetryWriter | None = None
        self.sinks: list = []
        self.errors: list = []          # sink failures (text), kept after the writer stopped
        self.rows_lost = 0              # records drained but not written by a failed sink
        self.unfinished = False         # the writer thread did not finish its last drain

    @staticmethod
    def for_controller(controller, capacity: int = 8192, decimation: int = 1) -> "Telemetry":
        """Sized for ``controller``: its network's outputs, its model's joints."""
        net = getattr(controller, "net", None)
        n = 0 if net is None else int(net.ws.phi.shape[0])
        joints = getattr(getattr(controller, "model", None), "n", 3)
        return Telemetry(n, capacity, decimation, joints)

    @property
    def dropped(self) -> int:
        return self.ring.dropped

    @property
    def pushed(self) -> int:
        return self.ring.pushed

    def record(self, t, k, meas, ref, tau, tau_raw, nn, tm, missed, flags, seq) -> bool:
        """Push one cycle's record (allocation-free, never blocks). ``nn``: the network output
        (float32/float64 array of length n_nn) or None."""
        if self.decimation > 1.0:
            self._phase += 1.0
            if self._phase < self.decimation:
                return True
            self._phase = 0.0
        return record_kernel(self._buf, self._ctr, t, k, meas.q, meas.qd, ref.q, ref.qd, tau,
                             tau_raw, meas.wrench, ref.f, self._nn if nn is None else nn, tm,
                             missed, flags, seq)

    # -- writer thread ---------------------------------------------------------------------------
    def start_writer(self, sinks, period: float = 0.05, on_drain=None, cpus=None, priority=None):
        """Start the non-real-time thread that drains the ring into ``sinks`` (``priority``:
        SCHED_FIFO priority of that thread, see realtime.set_helper_priority; None: OTHER)."""
        self.sinks = list(sinks)
        self.writer = TelemetryWriter(self, self.sinks, period, on_drain, cpus=cpus,
                                      priority=priority)
        self.writer.start()
        return self.writer

    def stop_writer(self) -> None:
        if self.writer is not None:
            self.writer.stop()
            if self.writer.is_alive():
                self.unfinished = True
            self.writer = None

    def status(self) -> dict:
        """``telemetry_complete`` (every record pushed reached every sink) and, if not, the
        reason in ``telemetry_error``; plus the counts."""
        why = list(self.errors)
        if self.dropped:
            why.append(f"{self.dropped} record(s) dropped: the ring was full (the writer fell "
                       "behind or stopped)")
        if self.unfinished:
            why.append("the telemetry writer did not finish its last drain")
        return {"telemetry_complete": not why, "telemetry_error": "; ".join(why) or None,
                "records": int(self.pushed), "dropped": int(self.dropped),
                "rows_lost": int(self.rows_lost),
                "paths": [getattr(s, "path", None) for s in self.sinks]}

    def sink_failed(self, sink, exc: BaseException, rows: int) -> None:
        """Writer side: ``sink`` raised; it is closed and dropped, the reason kept."""
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else repr(exc)
        self.errors.append(f"{getattr(sink, 'path', type(sink).__name__)}: {why}")
        self.rows_lost += rows
        log.error("telemetry sink %s failed, its log is incomplete: %s",
                  getattr(sink, "path", sink), why)
        try:
            sink.close()
        except Exception:  # noqa: BLE001 - already failing: the first error is the one kept
            pass


class TelemetryWriter(threading.Thread):
    """Drains a :class:`Telemetry` ring into sinks every ``period`` s; ``stop()`` drains the rest
    and closes the sinks. Runs at SCHED_OTHER (it demotes itself: threads inherit the creator's
    real-time policy; with ``priority`` it runs at SCHED_FIFO of that priority instead, see
    :func:`firmware_py.rt.realtime.set_helper_priority`) and optionally on ``cpus``."""

    def __init__(self, telemetry: Telemetry, sinks, period=0.05, on_drain=None, chunk=256,
                 cpus=None, priority=None):
        super().__init__(name="telemetry-writer", daemon=True)
        self.tel = telemetry
        self.sinks = sinks
        self.period = float(period)
        self.on_drain = on_drain
        self.chunk = int(chunk)
        self.cpus = cpus
        self.priority = priority
        self._stop_ev = threading.Event()
        self.written = 0
        self.error: BaseException | None = None

    def run(self):
        from firmware_py.rt.realtime import set_affinity, set_helper_priority

        set_helper_priority(self.priority)
        if self.cpus:
            try:
                set_affinity(self.cpus)
            except (OSError, ValueError):
                pass
        buf = np.zeros((self.chunk, self.tel.width))
        try:
            while not self._stop_ev.is_set():
                self._drain(buf)
                self._stop_ev.wait(self.period)
            self._drain(buf)
        except BaseException as e:   # never the loop's problem: counted as lost records
            self.error = e
            self.tel.errors.append(f"telemetry writer stopped: {e!r}")
            log.error("telemetry writer stopped: %s", e)
        finally:
            for s in self.sinks:
                try:
                    s.close()
                except Exception as e:  # noqa: BLE001
                    self.tel.sink_failed(s, e, 0)

    def _each(self, method: str, *a, rows: int = 0) -> None:
        for s in list(self.sinks):
            try:
                getattr(s, method, lambda *_: None)(*a)
            except Exception as e:  # noqa: BLE001 - a failed sink is dropped, the others go on
                self.sinks.remove(s)
                self.tel.sink_failed(s, e, rows)

    def _drain(self, buf):
        while True:
            n = self.tel.ring.drain(buf)
            if n:
                self._each("write", buf[:n], rows=n)
                self.written += n
            if self.on_drain is not None:
                self.on_drain()
            if n < buf.shape[0]:
                self._each("flush")
                return

    def stop(self, timeout: float = 10.0):
        self._stop_ev.set()
        self.join(timeout)


# -- sinks -----------------------------------------------------------------------------------------

class CsvSink:
    """CSV for PlotJuggler: header row, time first (``%.6f`` s), integers as integers."""

    def __init__(self, path, cols):
        self.path = str(path)
        self.cols = list(cols)
        self._f = files.open_output(self.path, "telemetry.path", buffering=1 << 16,
                                    what="telemetry log")
        self._f.write(",".join(self.cols) + "\n")
        fmts = ["%.6f"] + ["%d" if c in INTEGER_COLUMNS else "%.9g" for c in self.cols[1:]]
        self._fmt = ",".join(fmts) + "\n"
        self.rows = 0

    def write(self, rows: np.ndarray) -> None:
        # row by row: every C call that holds the GIL stays ~10 us (rows.tolist() of a whole
        # chunk holds it for hundreds of us, and the loop waits for the GIL at each wake-up)
        fmt, w = self._fmt, self._f.write
        for i in range(rows.shape[0]):
            w(fmt % tuple(rows[i].tolist()))
        self.rows += rows.shape[0]

    def flush(self) -> None:
        self._f.flush()               # to the OS at every drain: a killed run keeps its rows

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


class McapSink:
    """MCAP (Foxglove): JSON messages with a JSON Schema on topic ``/telemetry``."""

    TOPIC = "/telemetry"
    CHUNK = 32 * 1024      # bytes: a chunk is closed at every drain, at the latest at this size

    def __init__(self, path, cols, epoch_ns: int | None = None):
        try:
            from mcap.writer import Writer
        except ImportError as e:   # pragma: no cover
            raise ConfigError("log format", "mcap", "pip install mcap") from e
        self.path = str(path)
        self.cols = list(cols)
        self.epoch_ns = time.time_ns() if epoch_ns is None else int(epoch_ns)
        self._f = files.open_output(self.path, "telemetry.path", binary=True,
                                    what="telemetry log")
        self._w = Writer(self._f, chunk_size=self.CHUNK)
        self._w.start(profile="", library="firmware_py")
        self._layout = _message_layout(self.cols)
        sid = self._w.register_schema(name="firmware_py.Telemetry", encoding="jsonschema",
                                      data=json.dumps(message_schema(self._layout)).encode())
        self._ch = self._w.register_channel(topic=self.TOPIC, message_encoding="json",
                                            schema_id=sid, metadata=unit_metadata(self._layout))
        self.rows = 0

    def write(self, rows: np.ndarray) -> None:
        lay, ch, add, ep = self._layout, self._ch, self._w.add_message, self.epoch_ns
        for i in range(rows.shape[0]):
            r = rows[i].tolist()          # row by row: short GIL holds (see CsvSink.write)
            msg = row_message(lay, r)
            ns = ep + int(round(r[0] * 1e9))
            add(channel_id=ch, log_time=ns, publish_time=ns, data=json.dumps(msg).encode(),
                sequence=self.rows)
            self.rows += 1

    def flush(self) -> None:
        self._w.flush()      # the chunk in progress is closed and written: readable after a kill

    def close(self) -> None:
        if not self._f.closed:
            try:
                self._w.finish()
            finally:
                self._f.close()


#: the unit of each message field (MCAP and live channel metadata ``unit.FIELD``)
UNITS = {"t": "s", "cycle": "1", "q": "rad", "qdot": "rad/s", "q_d": "rad", "qdot_d": "rad/s",
         "tau": "N m", "tau_raw": "N m", "f_e": "N", "f_d": "N", "nn": "N m",
         "t_read_us": "us", "t_update_us": "us", "t_write_us": "us", "t_cycle_us": "us",
         "latency_us": "us", "missed": "cycles", "safety_flags": "bit set of Reason",
         "seq": "1"}


def message_schema(layout) -> dict:
    """The JSON Schema of one record message (:func:`_message_layout`)."""
    props = {}
    for name, idx in layout:
        if isinstance(idx, list):
            props[name] = {"type": "array", "items": {"type": "number"}}
        else:
            props[name] = {"type": "integer" if name in INTEGER_COLUMNS else "number"}
        if name in UNITS:
            props[name]["description"] = UNITS[name]
    return {"type": "object", "title": "firmware_py.Telemetry", "properties": props}


def unit_metadata(layout) -> dict:
    """Channel metadata: ``unit.FIELD`` -> unit, strings only (MCAP and Foxglove)."""
    return {f"unit.{name}": UNITS[name] for name, _ in layout if name in UNITS}


def row_message(layout, r) -> dict:
    """One record (a list of floats) as the message dict of :func:`message_schema`."""
    msg = {}
    for name, idx in layout:
        if isinstance(idx, list):
            msg[name] = [r[i] for i in idx]
        elif name in INTEGER_COLUMNS:
            msg[name] = int(r[idx])
        else:
            msg[name] = r[idx]
    return msg


def _message_layout(cols):
    """[(field, index | [indices])]: vector groups as arrays, everything else as scalars."""
    pos = {c: i for i, c in enumerate(cols)}
    out, used = [], set()
    grp = _groups_of(cols)
    for c in cols:
        if c in used:
            continue
        group = next((g for g, names in grp if c in names), None)
        if group is not None:
            names = dict(grp)[group]
            out.append((group, [pos[n] for n in names]))
            used.update(names)
        elif c.startswith("nn_"):
            nn = [n for n in cols if n.startswith("nn_")]
            out.append(("nn", [pos[n] for n in nn]))
            used.update(nn)
        else:
            out.append((c, pos[c]))
            used.add(c)
    return out


def sinks_for(path, cols, fmt: str | None = None) -> list:
    """Sinks for a log path: ``.csv`` -> CSV, ``.mcap`` -> MCAP (``fmt`` overrides; "both"
    writes PATH.csv and PATH.mcap). A path that cannot be written: ConfigError(telemetry.path).
    The live view: :mod:`firmware_py.telemetry_live`."""
    path = str(path)
    fmt = fmt or ("mcap" if path.endswith(".mcap") else "csv" if path.endswith(".csv") else None)
    if fmt == "csv":
        makers = [(CsvSink, path)]
    elif fmt == "mcap":
        makers = [(McapSink, path)]
    elif fmt == "both":
        stem = path.rsplit(".", 1)[0] if path.endswith((".csv", ".mcap")) else path
        makers = [(CsvSink, stem + ".csv"), (McapSink, stem + ".mcap")]
    else:
        raise ConfigError("log", path, "a path ending in .csv or .mcap")
    out = []
    try:
        for cls, p in makers:
            try:
                out.append(cls(p, cols))
            except OSError as exc:
                raise ConfigError("telemetry.path", p, f"a writable telemetry log "
                                  f"({exc.strerror or exc!r})") from None
    except BaseException:
        for s in out:
            s.close()
        raise
    return out


def read_log(path, info: dict | None = None) -> dict:
    """{column: float64 array} from a CSV or MCAP telemetry log, also of a killed run.

    ``info`` (optional dict) receives ``complete`` (False: the MCAP had no footer / summary and
    was read with the stream reader up to its last complete record, or the CSV's last line was
    cut) and ``reader``. Only a regular file of at most ``files.LOG_CAP`` is read; anything
    else, or a file that is not a telemetry log, is ConfigError("log")."""
    path = str(path)
    info = {} if info is None else info
    if path.endswith(".mcap"):
        with files.open_input(path, "log", cap=files.LOG_CAP, what="telemetry log") as f:
            return _read_mcap(f, path, info)
    data = files.read_bytes(path, "log", cap=files.LOG_CAP, what="telemetry log")
    info.update(complete=True, reader="csv")
    if data and not data.endswith(b"\n"):        # a killed writer: the last line may be cut
        data = data[:data.rfind(b"\n") + 1]
        info["complete"] = False
    head, _, body = data.partition(b"\n")
    header = head.decode("utf-8", "replace").strip().split(",")
    if not header or header[0] != "t" or len(header) != len(set(header)):
        raise ConfigError("log", path, "a telemetry CSV whose first column is t")
    try:
        arr = np.loadtxt(io.BytesIO(body), delimiter=",", ndmin=2) if body.strip() \
            else np.zeros((0, len(header)))
    except ValueError as exc:
        raise ConfigError("log", path, f"a telemetry CSV of numbers ({exc})") from None
    if arr.shape[1] != len(header):
        raise ConfigError("log", path, f"rows of {len(header)} numbers (the header's columns)")
    return {c: arr[:, i] for i, c in enumerate(header)}


def _read_mcap(f, path, info) -> dict:
    from mcap.reader import make_reader

    rows = []
    try:
        for _schema, _ch, msg in make_reader(f).iter_messages(topics=[McapSink.TOPIC]):
            rows.append(json.loads(msg.data))
        info.update(complete=True, reader="mcap")
    except Exception:  # noqa: BLE001 - no footer / summary, or damaged (a killed run)
        f.seek(0)                 # no footer / summary (a killed run): the stream reader
        rows = _stream_rows(f, path)
        info.update(complete=False, reader="mcap stream")
    if not rows:
        raise ConfigError("log", path, "an MCAP file with /telemetry messages")
    out = {}
    grp = dict(groups(len(rows[0].get("tau_raw") or ()) or 3))
    try:
        for key, val in rows[0].items():
            if isinstance(val, list):
                names = grp.get(key) or [f"nn_{i + 1}" for i in range(len(val))]
                for i, n in enumerate(names):
                    out[n] = np.array([r[key][i] for r in rows], float)
            else:
                out[key] = np.array([r[key] for r in rows], float)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise ConfigError("log", path, f"telemetry messages of one layout ({exc!r})") from None
    return out


def _stream_rows(f, path) -> list:
    """The /telemetry messages of an MCAP read record by record, up to the first record that is
    cut or damaged (the tail of a killed run)."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    rows, topic_ids = [], set()
    try:
        for rec in StreamReader(f, record_size_limit=64 << 20).records:
            if isinstance(rec, Channel) and rec.topic == McapSink.TOPIC:
                topic_ids.add(rec.id)
            elif isinstance(rec, Message) and rec.channel_id in topic_ids:
                rows.append(json.loads(rec.data))
    except Exception:  # noqa: BLE001 - the damaged tail (any decoder's error): keep the rest
        pass
    return rows
