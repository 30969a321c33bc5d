"""The DBC is generated from drivers/pdo_map.py with cantools, and the committed file is that
text; the table's struct formats and cantools agree on every PDO."""
from __future__ import annotations

import os
import struct
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import pdo_map as pm

cantools = pytest.importorskip("cantools")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DBC = os.path.join(ROOT, "drivers", "firmware_py.dbc")


def test_committed_dbc_is_the_generated_text():
    from drivers.dbc import dbc_text

    with open(DBC, encoding="ascii", newline="") as f:
        committed = f.read()
    assert committed == dbc_text(), "regenerate: python -m drivers.dbc > drivers/firmware_py.dbc"


def test_generator_cli_prints_it_and_checks_it():
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-m", "drivers.dbc"], capture_output=True, env=env,
                       timeout=60, cwd=ROOT, check=False)
    assert r.returncode == 0
    with open(DBC, "rb") as f:
        assert r.stdout == f.read()
    r = subprocess.run([sys.executable, "-m", "drivers.dbc", "--check", DBC], capture_output=True,
                       env=env, timeout=60, cwd=ROOT, check=False)
    assert r.returncode == 0 and b"up to date" in r.stderr


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(DBC)


def test_every_frame_of_the_bus_is_declared(db):
    want = {0x000: ("NMT", 2), 0x080: ("SYNC", 0)}
    for n in pm.NODE_IDS:
        want |= {0x080 + n: (f"EMCY_Node{n}", 8), 0x180 + n: (f"TPDO1_Node{n}", 8),
                 0x280 + n: (f"TPDO2_Node{n}", 4), 0x200 + n: (f"RPDO1_Node{n}", 4),
                 0x580 + n: (f"SDO_Response_Node{n}", 8), 0x600 + n: (f"SDO_Request_Node{n}", 8),
                 0x700 + n: (f"Heartbeat_Node{n}", 1)}
    assert {m.frame_id: (m.name, m.length) for m in db.messages} == want
    assert not any(m.is_extended_frame for m in db.messages)
    # senders: the master sends NMT, SYNC, RxPDOs and SDO requests; each drive the rest
    for m in db.messages:
        master = m.frame_id in (0x000, 0x080) or 0x200 < m.frame_id < 0x280 or 0x600 < m.frame_id < 0x680
        assert m.senders == (["Master"] if master else [f"Joint{m.frame_id & 0x7F}"])


def test_standard_mapping_objects():
    assert [(e.index, e.bits, e.signed) for e in pm.RPDO1.entries] == [(0x6040, 16, False), (0x6071, 16, True)]
    assert [(e.index, e.bits, e.signed) for e in pm.TPDO1.entries] == [(0x6064, 32, True), (0x606C, 32, True)]
    assert [(e.index, e.bits, e.signed) for e in pm.TPDO2.entries] == [(0x6041, 16, False), (0x6077, 16, True)]
    assert (pm.RPDO1.struct_format, pm.TPDO1.struct_format, pm.TPDO2.struct_format) == ("<Hh", "<ii", "<Hh")
    assert pm.TPDO1.entries[1].mapping_word == 0x606C0020
    assert (pm.RPDO1.mapping_index, pm.TPDO2.mapping_index, pm.TPDO2.communication_index) == \
        (0x1600, 0x1A01, 0x1801)
    assert pm.STANDARD_RPDO == (((0x6040, 0), (0x6071, 0)),)
    assert pm.STANDARD_TPDO == (((0x6064, 0), (0x606C, 0)), ((0x6041, 0), (0x6077, 0)))
    assert pm.PDO_OBJECT_TYPES[0x606C] == ("i", 32) and pm.PDO_OBJECT_TYPES[0x6060] == ("b", 8)
    assert all(pm.OBJECTS[e.index] is e for p in pm.PDOS for e in p.entries)


def _values(pdo):
    return st.tuples(*(st.integers(e.minimum, e.maximum) for e in pdo.entries))


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(pm.NODE_IDS), st.data())
def test_struct_formats_and_cantools_agree(db, node, data):
    for pdo in pm.PDOS:
        vals = data.draw(_values(pdo))
        raw = struct.pack(pdo.struct_format, *vals)
        msg = db.get_message_by_frame_id(pdo.cob_id(node))
        sig = dict(zip((e.name for e in pdo.entries), vals))
        assert msg.encode(sig) == raw
        assert msg.decode(raw) == sig


@settings(deadline=None)
@given(st.integers(0, 0xFFFF), st.integers(0, 0xFF), st.integers(0, 0xFFFFFFFF))
def test_sdo_frames_decode(db, index, sub, value):
    raw = struct.pack("<BHBI", 0x43, index, sub, value)       # expedited upload response, 4 bytes
    d = db.decode_message(0x581, raw, decode_choices=False)
    assert d == {"SDO_Resp_Command": 0x43, "SDO_Resp_Index": index, "SDO_Resp_SubIndex": sub,
                 "SDO_Resp_Data": value}
    req = db.decode_message(0x601, struct.pack("<BHBI", 0x40, index, sub, 0))
    assert req["SDO_Req_Command"] == "UploadRequest" and req["SDO_Req_Index"] == index


def test_no_comment_contradicts_the_timing_doc(db):
    with open(DBC, encoding="ascii") as f:
        text = f.read()
    assert "applied at the next SYNC" not in text        # docs/protocols.md, Timing
    assert "Generated from drivers/pdo_map.py" in text
