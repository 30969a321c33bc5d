"""Serial F/T protocol: CRC, frame/command round-trips, streaming parser resync under fuzzing."""
from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

from drivers import ft_protocol as ft
from firmware_py.errors import ConfigError

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocols.md"

i32 = st.integers(ft.COUNTS_MIN, ft.COUNTS_MAX)
counts6 = st.tuples(*[i32] * 6)
frames_st = st.builds(ft.FtFrame, st.integers(0, 0xFFFF), counts6, st.integers(0, 0xFF))


def crc_bitwise(data: bytes) -> int:
    """Reference CRC-16/CCITT-FALSE, bit by bit."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def enc(f: ft.FtFrame) -> bytes:
    return ft.frame_bytes(f.seq, f.counts, f.status)


# ----------------------------------------------------------------------------- CRC

def test_crc_check_value():
    assert ft.crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc_bitwise(b"123456789") == 0x29B1
    assert ft.crc16_ccitt_false(b"") == 0xFFFF


@given(st.binary(max_size=64))
def test_crc_matches_reference(data):
    assert ft.crc16_ccitt_false(data) == crc_bitwise(data)


# ----------------------------------------------------------------------------- data frames

@given(st.integers(-(2**20), 2**20), counts6, st.integers(0, 0xFF), st.integers(0, 5))
def test_frame_roundtrip(seq, counts, status, offset):
    buf = bytearray(ft.FRAME_LEN + offset)
    assert ft.encode_frame(buf, seq, counts, status, offset=offset) == 0
    raw = bytes(buf[offset:])
    assert raw[:2] == b"\xAA\x55" and len(raw) == 31
    assert int.from_bytes(raw[29:31], "little") == crc_bitwise(raw[2:29])
    assert ft.decode_frame(raw) == (seq & 0xFFFF, counts, status)


def test_frame_limits_layout():
    raw = ft.frame_bytes(0xFFFF, (ft.COUNTS_MAX, ft.COUNTS_MIN, 0, -1, 1, ft.COUNTS_MAX), 0xFF)
    assert raw[2:4] == b"\xFF\xFF"
    assert raw[4:8] == b"\xFF\xFF\xFF\x7F" and raw[8:12] == b"\x00\x00\x00\x80"
    assert raw[28] == 0xFF


@given(st.lists(st.one_of(st.integers(-(2**40), 2**40), st.floats(allow_nan=True, allow_infinity=True)),
                min_size=6, max_size=6))
def test_frame_saturation(values):
    buf = bytearray(ft.FRAME_LEN)
    sat = ft.encode_frame(buf, 1, values, 0)
    got = ft.decode_frame(buf).counts
    for i, v in enumerate(values):
        if isinstance(v, float) and math.isnan(v):
            assert got[i] == 0 and sat >> i & 1
            continue
        r = v if isinstance(v, int) else (round(v) if math.isfinite(v) else v)
        if ft.COUNTS_MIN <= r <= ft.COUNTS_MAX:
            assert got[i] == r and not sat >> i & 1
        else:
            assert got[i] == (ft.COUNTS_MAX if r > 0 else ft.COUNTS_MIN) and sat >> i & 1


def test_frame_bad_arguments():
    with pytest.raises(ConfigError):
        ft.encode_frame(bytearray(31), 0, (0,) * 6, 256)
    with pytest.raises(ConfigError):
        ft.encode_frame(bytearray(31), 0, (0,) * 5, 0)
    with pytest.raises(ValueError):
        ft.encode_frame(bytearray(30), 0, (0,) * 6, 0)
    good = ft.frame_bytes(1, (1, 2, 3, 4, 5, 6), 0)
    for bad in (good[:-1], b"\x00\x00" + good[2:], good[:10] + bytes([good[10] ^ 1]) + good[11:]):
        with pytest.raises(ValueError):
            ft.decode_frame(bad)


# ----------------------------------------------------------------------------- parser

@given(st.lists(frames_st, max_size=12), st.lists(st.integers(0, 400), max_size=10))
def test_parser_any_chunking(frames, cuts):
    stream = b"".join(enc(f) for f in frames)
    points = sorted({min(c, len(stream)) for c in cuts})
    p, out = ft.FrameParser(), []
    prev = 0
    for c in points + [len(stream)]:
        p.feed(stream[prev:c], out)
        prev = c
    assert out == frames
    assert p.crc_errors == 0 and p.bytes_dropped == 0 and p.pending == 0 and p.frames == len(frames)


def test_parser_byte_by_byte_and_leading_garbage():
    frames = [ft.FtFrame(i, (i, -i, 2 * i, 0, 0, 7), 0) for i in range(5)]
    stream = b"\x55\xAA\xAA\x00" + b"".join(map(enc, frames))
    p = ft.FrameParser()
    out = [f for b in stream for f in p.feed(bytes([b]))]
    assert out == frames and p.bytes_dropped == 4


def test_parser_sequence_statistics():
    seqs = [65533, 65534, 65535, 0, 1, 4, 5, 5, 2]
    stream = b"".join(enc(ft.FtFrame(s, (0,) * 6, 0)) for s in seqs)
    p = ft.FrameParser()
    assert [f.seq for f in p.feed(stream)] == seqs
    # 1 -> 4 misses 2 frames; 5 -> 5 repeat and 5 -> 2 backwards are gaps without missed frames
    assert (p.seq_gaps, p.frames_missed, p.last_seq) == (3, 2, 2)
    p.reset()
    assert p.last_seq is None and p.pending == 0


def test_parser_false_sync_inside_data():
    # a channel containing 0xAA 0x55 creates a false sync candidate; the real frames still parse
    frames = [ft.FtFrame(7, (0x55AA, 0x55AA55AA, 0, 0, 0, 0), 0x55),
              ft.FtFrame(8, (-0x55AB, 0, 0, 0, 0, 0x7FAA55AA), 0xAA)]
    stream = enc(frames[0])[:20] + b"".join(map(enc, frames))
    p = ft.FrameParser()
    assert p.feed(stream) == frames and p.crc_errors >= 1


# fuzzing: mutations applied to a stream of valid frames
_mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 30), st.integers(1, 255)),
    st.tuples(st.just("truncate"), st.integers(0, 30)),
    st.tuples(st.just("delete"), st.integers(0, 30), st.integers(1, 8)),
    st.tuples(st.just("insert_inside"), st.integers(1, 30), st.binary(min_size=1, max_size=12)),
    st.tuples(st.just("insert_before"), st.sampled_from([b"\xAA", b"\xAA\x55", b"\x55", b"\xAA\x55\x00"])
              | st.binary(min_size=1, max_size=40)),
)


@given(st.lists(frames_st, min_size=1, max_size=10),
       st.lists(st.tuples(st.integers(0, 9), _mutation), max_size=8),
       st.lists(st.integers(0, 400), max_size=6), st.binary(max_size=40))
def test_parser_fuzz_recovers_untouched_frames(frames, mutations, cuts, tail):
    segments = [bytearray(enc(f)) for f in frames]
    prefixes = [bytearray() for _ in frames]
    touched = [False] * len(frames)
    for idx, m in mutations:
        i = idx % len(frames)
        seg = segments[i]
        kind = m[0]
        if kind == "flip" and m[1] < len(seg):
            seg[m[1]] ^= m[2]
            touched[i] = True
        elif kind == "truncate" and m[1] < len(seg):
            del seg[m[1]:]
            touched[i] = True
        elif kind == "delete" and m[1] < len(seg):
            del seg[m[1]:m[1] + m[2]]
            touched[i] = True
        elif kind == "insert_inside" and m[1] < len(seg):
            seg[m[1]:m[1]] = m[2]
            touched[i] = True
        elif kind == "insert_before":
            prefixes[i] += m[1]
    stream = b"".join(bytes(p) + bytes(s) for p, s in zip(prefixes, segments)) + tail

    parser, out = ft.FrameParser(), []
    prev = 0
    for c in sorted({min(c, len(stream)) for c in cuts}) + [len(stream)]:
        parser.feed(stream[prev:c], out)  # must never raise
        prev = c

    # every frame returned is CRC-valid and present verbatim in the stream
    for f in out:
        assert enc(f) in stream
    assert len(stream) == ft.FRAME_LEN * parser.frames + parser.bytes_dropped + parser.pending
    assert parser.frames == len(out)

    # untouched frames come out, in order
    originals = [f for f, t in zip(frames, touched) if not t]
    it = iter(out)
    missing = sum(1 for f in originals if not any(g == f for g in it))
    foreign = [f for f in out if f not in frames]
    # Without a CRC-16 collision (a damaged candidate that passes the CRC by chance, p = 2^-16)
    # nothing may be lost; a 31-byte false frame can overlap at most two genuine frames.
    assert missing <= 2 * len(foreign), (missing, foreign)


@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=8))
def test_parser_random_garbage_never_raises(data, cuts):
    p, out = ft.FrameParser(), []
    prev = 0
    for c in sorted({min(c, len(data)) for c in cuts}) + [len(data)]:
        p.feed(data[prev:c], out)
        prev = c
    for f in out:
        assert enc(f) in data
    assert p.pending < ft.FRAME_LEN


# ----------------------------------------------------------------------------- commands

_cmd_st = st.one_of(
    st.sampled_from([ft.FtCommand(ft.CommandId.START_STREAM), ft.FtCommand(ft.CommandId.STOP_STREAM),
                     ft.FtCommand(ft.CommandId.CLEAR_TARE)]),
    st.integers(1, 0xFFFF).map(lambda v: ft.FtCommand(ft.CommandId.TARE, v)),
    st.integers(ft.RATE_MIN_HZ, ft.RATE_MAX_HZ).map(lambda v: ft.FtCommand(ft.CommandId.SET_RATE, v)),
    st.sampled_from(ft.BAUD_RATES).map(lambda v: ft.FtCommand(ft.CommandId.SET_BAUD, v)),
)


@given(_cmd_st)
def test_command_roundtrip(cmd):
    raw = ft.command_bytes(cmd.command, cmd.value)
    assert raw[:2] == b"\xA5\x5A" and raw[2] == cmd.command and raw[3] == len(raw) - 6
    assert int.from_bytes(raw[-2:], "little") == crc_bitwise(raw[2:-2])
    p = ft.CommandParser()
    assert p.feed(raw) == [cmd] and p.pending == 0


def test_command_encoding_examples():
    assert ft.command_bytes(ft.CommandId.TARE) == ft.command_bytes(ft.CommandId.TARE, 100)
    assert ft.command_bytes(ft.CommandId.SET_RATE, 1000)[4:6] == (1000).to_bytes(2, "little")
    assert ft.command_bytes(ft.CommandId.SET_BAUD, 921600)[3] == 4


@pytest.mark.parametrize("cmd,value,field", [
    (ft.CommandId.SET_RATE, 0, "rate_hz"), (ft.CommandId.SET_RATE, 9000, "rate_hz"),
    (ft.CommandId.SET_BAUD, 12345, "baud"), (ft.CommandId.TARE, 0, "tare_samples"),
    (ft.CommandId.START_STREAM, 5, "value"), (0x7F, None, "command"), (ft.CommandId.SET_RATE, 1.5, "value"),
])
def test_command_rejected(cmd, value, field):
    with pytest.raises(ConfigError) as ei:
        ft.command_bytes(cmd, value)
    assert ei.value.field == field


def _raw_command(cid: int, payload: bytes) -> bytes:
    body = bytes([cid, len(payload)]) + payload
    return b"\xA5\x5A" + body + ft.crc16_ccitt_false(body).to_bytes(2, "little")


def test_command_parser_rejects_valid_crc_but_bad_content():
    good = ft.command_bytes(ft.CommandId.START_STREAM)
    stream = (_raw_command(0x7E, b"") + _raw_command(ft.CommandId.SET_RATE, b"\x01")
              + _raw_command(ft.CommandId.SET_BAUD, (1234).to_bytes(4, "little")) + good)
    p = ft.CommandParser()
    assert p.feed(stream) == [ft.FtCommand(ft.CommandId.START_STREAM)]
    assert p.rejected == 3 and p.commands == 1


@given(st.lists(_cmd_st, min_size=1, max_size=8), st.lists(st.binary(max_size=12), min_size=8, max_size=8),
       st.lists(st.integers(0, 100), max_size=5))
def test_command_parser_fuzz(cmds, garbage, cuts):
    stream = b"".join(g + ft.command_bytes(c.command, c.value) for g, c in zip(garbage, cmds))
    p, out = ft.CommandParser(), []
    prev = 0
    for c in sorted({min(c, len(stream)) for c in cuts}) + [len(stream)]:
        p.feed(stream[prev:c], out)
        prev = c
    for c in out:
        assert ft.command_bytes(c.command, c.value) in stream
    it = iter(out)
    missing = sum(1 for c in cmds if not any(g == c for g in it))
    foreign = [c for c in out if c not in cmds]
    assert missing <= 2 * len(foreign)


# ----------------------------------------------------------------------------- config / calibration

def test_stream_config():
    assert ft.max_rate_hz(115200) == 371
    assert ft.check_stream_config(1000, 460800) == (1000, 460800)
    with pytest.raises(ConfigError) as ei:
        ft.check_stream_config(1000, 115200)
    assert ei.value.field == "rate_hz"
    with pytest.raises(ConfigError) as ei:
        ft.check_stream_config(100, 1200)
    assert ei.value.field == "baud"


@given(counts6)
def test_calibration_roundtrip(counts):
    cal = ft.FtCalibration((1e6, 2e5))
    si = cal.to_si(counts)
    assert si[2] == pytest.approx(counts[2] / 1e6) and si[5] == pytest.approx(counts[5] / 2e5)
    assert cal.to_counts(si) == list(counts)
    out = [0.0] * 6
    assert cal.to_si(counts, out) is out and out == si


def test_calibration_offset_and_errors():
    cal = ft.FtCalibration((1000.0,) * 6, offset=(10, 0, 0, 0, 0, 0))
    assert cal.to_si((1010, 0, 0, 0, 0, 0))[0] == 1.0
    for bad in [(0, 1), (1, 2, 3), (math.inf, 1)]:
        with pytest.raises(ConfigError):
            ft.FtCalibration(bad)
    with pytest.raises(ConfigError):
        ft.FtCalibration(offset=(0,) * 5)


# ----------------------------------------------------------------------------- docs agree

def test_docs_example_frames_decode():
    text = DOC.read_text()
    data = [bytes.fromhex(m) for m in re.findall(r"^((?:AA 55|A5 5A)(?: [0-9A-F]{2})+)\s*$", text, re.M)]
    assert data, "docs/protocols.md lost its example frames"
    for raw in data:
        if raw[:2] == ft.SYNC:
            p = ft.FrameParser()
            assert len(p.feed(raw)) == 1
        else:
            assert len(ft.CommandParser().feed(raw)) == 1
