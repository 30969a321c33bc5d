"""Live telemetry: the executive's records streamed to Foxglove over its WebSocket protocol.

:class:`LiveSink` is a telemetry sink (like :class:`firmware_py.telemetry.CsvSink`) drained by
the non-real-time writer thread, never by the loop. It runs foxglove-sdk's WebSocket server on
127.0.0.1 only (``nnctl hil --live``, ``[telemetry] live_port``; extra ``live``) with:

* ``/telemetry``: the same JSON messages and JSON Schema as the MCAP log's channel, units in the
  schema's field descriptions and in the channel metadata (``unit.q = rad``, ...);
* ``/safety``: a ``foxglove.Log`` message (Foxglove's own schema) each time the record's safety
  flags change, naming the reasons (:class:`firmware_py.safety.Reason`).

Open it in Foxglove: "Open connection", ``ws://127.0.0.1:PORT``.
"""
from __future__ import annotations

import time

from firmware_py.errors import ConfigError
from firmware_py.telemetry import _message_layout, message_schema, row_message, unit_metadata

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def _reasons(flags: int) -> str:
    try:
        from firmware_py.safety import Reason
    except ImportError:      # pragma: no cover
        return f"0x{flags:x}"
    names = [r.name for r in Reason if r.value > 0 and flags & (1 << r.value)]
    return ", ".join(names) if names else "none"


class LiveSink:
    """A Foxglove WebSocket server on ``host:port`` (0: a free port, see :attr:`port`)."""

    TOPIC = "/telemetry"
    SAFETY_TOPIC = "/safety"

    def __init__(self, cols, port: int = 8765, host: str = "127.0.0.1",
                 epoch_ns: int | None = None, name: str = "firmware_py"):
        try:
            import foxglove
            from foxglove.channels import LogChannel
        except ImportError as e:
            raise ConfigError("live", "foxglove-sdk", "installed: pip install "
                              "'firmware_py[live]'") from e
        if host not in LOOPBACK:
            raise ConfigError("live host", host, "127.0.0.1 (the live view is local only)")
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ConfigError("live-port", port, "a TCP port 0..65535 (0: any free one)")
        self.cols = list(cols)
        self.epoch_ns = time.time_ns() if epoch_ns is None else int(epoch_ns)
        self._layout = _message_layout(self.cols)
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port,
                                                context=self._ctx)
        except Exception as e:  # noqa: BLE001 - port taken, ...: a named error, exit 2
            raise ConfigError("live-port", port, f"a free TCP port on {host} ({e})") from None
        self.port = int(self.server.port)
        self.url = f"ws://{host}:{self.port}"
        self._ch = foxglove.Channel(self.TOPIC, schema=message_schema(self._layout),
                                    metadata=unit_metadata(self._layout), context=self._ctx)
        self._log = LogChannel(self.SAFETY_TOPIC, context=self._ctx)
        self._flags_col = self.cols.index("safety_flags") if "safety_flags" in self.cols else None
        self._flags = 0
        self.rows = 0

    def write(self, rows) -> None:
        from foxglove.messages import Log, LogLevel, Timestamp

        lay, ch, ep, fc = self._layout, self._ch, self.epoch_ns, self._flags_col
        for i in range(rows.shape[0]):
            r = rows[i].tolist()
            ns = ep + int(round(r[0] * 1e9))
            ch.log(row_message(lay, r), log_time=ns)
            if fc is not None and int(r[fc]) != self._flags:
                self._flags = int(r[fc])
                self._log.log(Log(timestamp=Timestamp(ns // 1_000_000_000, ns % 1_000_000_000),
                                  level=LogLevel.Warning if self._flags else LogLevel.Info,
                                  message=f"t = {r[0]:.4f} s: safety flags "
                                          f"{_reasons(self._flags)}",
                                  name="firmware_py.safety"), log_time=ns)
            self.rows += 1

    def close(self) -> None:
        server, self.server = getattr(self, "server", None), None
        if server is not None:
            server.stop()
