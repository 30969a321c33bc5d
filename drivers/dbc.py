"""Generate the bus's DBC from :mod:`drivers.pdo_map` with cantools.

    python -m drivers.dbc > drivers/firmware_py.dbc       # regenerate the committed file
    python -m drivers.dbc --check drivers/firmware_py.dbc # exit 1 if it differs

:func:`database` is the cantools Database (per node 1..3: EMCY, TPDOs, RPDOs, SDO request /
response, heartbeat; plus NMT and SYNC), :func:`dbc_text` its DBC text. The text is
deterministic (same table -> same bytes); tests/test_dbc.py checks the committed file.
"""
from __future__ import annotations

import sys

from drivers import pdo_map as pm

MASTER = "Master"
DB_COMMENT = ("firmware_py joint-drive CAN bus: CANopen pre-defined connection set, CiA 402 "
              "cyclic synchronous torque with the standard PDO mapping. Node ids 1..3 = joints "
              "1..3. Generated from drivers/pdo_map.py by `python -m drivers.dbc`; tables: "
              "docs/protocols.md.")


def _node(n: int) -> str:
    return f"Joint{n}"


def _signals(entries, receivers):
    from cantools.database.can import Signal
    from cantools.database.conversion import BaseConversion

    out, start = [], 0
    for e in entries:
        conv = BaseConversion.factory(scale=1, offset=0,
                                      choices=dict(e.choices) if e.choices else None,
                                      is_float=False)
        out.append(Signal(e.name, start, e.bits, "little_endian", e.signed, conversion=conv,
                          minimum=e.minimum, maximum=e.maximum, unit=e.unit or None,
                          comment=e.comment or None, receivers=list(receivers)))
        start += e.bits
    return out


def _message(frame_id, name, dlc, entries, sender, receivers, comment):
    from cantools.database.can import Message

    return Message(frame_id=frame_id, name=name, length=dlc,
                   signals=_signals(entries, receivers), comment=comment, senders=[sender],
                   is_extended_frame=False)


def database(node_ids=pm.NODE_IDS):
    """The cantools Database of the bus for ``node_ids``."""
    from cantools.database.can import Database, Node

    nodes = [Node(MASTER, "Controller (CANopen NMT master, SYNC producer, SDO client, "
                          "heartbeat consumer).")]
    nodes += [Node(_node(n), f"Joint {n} drive, CANopen node id {n}.") for n in node_ids]
    drives = [_node(n) for n in node_ids]
    msgs = []
    for f in (pm.NMT, pm.SYNC):
        msgs.append(_message(f.cob_id(), f.name, f.dlc, f.entries, MASTER, drives, f.comment))
    for n in node_ids:
        me = _node(n)
        per_node = [(f.cob_id(n), f.name, f.dlc, f.entries, f.producer, f.comment)
                    for f in pm.SERVICES if f.per_node]
        per_node += [(p.cob_id(n), p.name, p.dlc, p.entries,
                      "master" if p.direction == "rx" else "drive", p.comment) for p in pm.PDOS]
        for fid, name, dlc, entries, producer, comment in per_node:
            sender, recv = (MASTER, [me]) if producer == "master" else (me, [MASTER])
            msgs.append(_message(fid, f"{name}_Node{n}", dlc, entries, sender, recv,
                                 f"{comment} Node {n}."))
    msgs.sort(key=lambda m: m.frame_id)
    return Database(messages=msgs, nodes=nodes, version="firmware_py 2",
                    sort_signals=None)


def dbc_text(node_ids=pm.NODE_IDS) -> str:
    db = database(node_ids)
    text = db.as_dbc_string()
    # the database comment (cantools keeps none for a Database built in code)
    return text.replace("\nCM_ ", f'\nCM_ "{DB_COMMENT}";\nCM_ ', 1)


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m drivers.dbc",
                                description="print the bus's DBC (generated from drivers/pdo_map.py)")
    p.add_argument("--check", metavar="FILE", help="compare with FILE instead; exit 1 if it differs")
    args = p.parse_args(argv)
    text = dbc_text()
    if args.check:
        with open(args.check, encoding="ascii", newline="") as f:
            same = f.read() == text
        print(f"{args.check}: {'up to date' if same else 'differs: regenerate it with python -m drivers.dbc'}",
              file=sys.stderr)
        return 0 if same else 1
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
