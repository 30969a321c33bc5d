"""drivers.can_bus.open_bus: a bus by interface name, and SocketCAN by name from the
deployment TOML (this machine has no SocketCAN interface: the same code path runs down to
``can.Bus(interface="socketcan", channel=...)``, which the test hands to the virtual back-end)."""
from __future__ import annotations

import os

import can
import numpy as np
import pytest

import drivers.can_bus as cb
from firmware_py.config import parse_config
from firmware_py.errors import ConfigError
from hil.emulator import Emulator, EmulatorThread

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _deploy_config(interface: str, channel: str):
    with open(os.path.join(ROOT, "examples", "deploy.toml")) as f:
        text = f.read()
    text = text.replace('interface = "socketcand"', f'interface = "{interface}"', 1)
    text = text.replace('channel = "can0"', f'channel = "{channel}"', 1)
    cfg = parse_config(text, "deploy-test.toml")
    can_sec = cfg.sections["drivers.can"]
    assert (can_sec.interface, can_sec.channel) == (interface, channel)
    return cfg


def test_open_virtual_by_name():
    bus = cb.open_bus("virtual", "test-open-by-name")
    try:
        assert isinstance(bus, can.BusABC) and cb.channel_name(bus) == "test-open-by-name"
    finally:
        bus.shutdown()


@pytest.mark.parametrize("interface, channel, field", [
    ("udp_multicast", "x", "interface"),
    ("vcan", "x", "interface"),
    ("slcan", "/dev/does-not-exist", "channel"),
    ("socketcan", "can9", "channel"),
    ("socketcan", "can0; rm -rf /", "channel"),
    ("socketcand", "can0", "channel"),           # nothing listens on port 1
])
def test_bad_buses_are_named_errors(interface, channel, field):
    kw = {"port": 1} if interface == "socketcand" else {}
    with pytest.raises(ConfigError) as e:
        cb.open_bus(interface, channel, **kw)
    assert e.value.field == field


def test_socketcan_missing_interface_says_how_to_bring_it_up():
    cfg = _deploy_config("socketcan", "can0")
    if os.path.exists("/sys/class/net/can0"):
        pytest.skip("this machine has a can0")
    with pytest.raises(ConfigError) as e:
        cb.open_bus_from_config(cfg.sections["drivers.can"])
    assert e.value.field == "channel"
    assert "ip link set can0 up type can bitrate 1000000" in e.value.allowed


def test_socketcan_by_name_from_the_deployment_toml(monkeypatch):
    """interface = "socketcan", channel = "canT1": the builder's open_drives (nnctl run and
    nnctl hil) -> CanDriveSet ->
    open_bus -> can.Bus(interface="socketcan", channel="canT1") (no bitrate: the kernel's); the
    test maps that call to python-can's virtual back-end, where the emulator's drives answer,
    and arms them."""
    from drivers.can_drives import DriveCalibration
    from firmware_py.system.builder import open_drives

    calls = []
    real_bus = can.Bus

    def bus(*args, **kwargs):
        calls.append(dict(kwargs))
        if kwargs.get("interface") == "socketcan":
            kwargs["interface"] = "virtual"
        return real_bus(*args, **kwargs)

    monkeypatch.setattr(can, "Bus", bus)
    monkeypatch.setattr(cb, "_check_netdev", lambda channel: None)    # no /sys/class/net here
    cfg = _deploy_config("socketcan", "canT1")
    th = EmulatorThread(Emulator(), "canT1")
    ds = open_drives(cfg, __import__("time").monotonic, DriveCalibration())
    th.start()
    try:
        assert [c for c in calls if c["interface"] == "socketcan"] == [
            {"interface": "socketcan", "channel": "canT1"}]
        ds.read_timeout, ds.enable_timeout, ds.probe_timeout = 1.0, 30.0, 0.5
        ds.enable()
        q, qd = np.zeros(3), np.zeros(3)
        assert ds.read(q, qd) >= 0 and ds.operation_enabled
    finally:
        ds.close()
        th.stop()


def test_open_bus_from_config_dict_socketcand_and_virtual():
    bus = cb.open_bus_from_config({"interface": "virtual", "channel": "test-cfg-dict",
                                   "bitrate": 1_000_000})
    bus.shutdown()
    with pytest.raises(ConfigError) as e:
        cb.open_bus_from_config({"interface": "socketcand", "channel": "can0",
                                 "host": "127.0.0.1", "port": 1})
    assert e.value.field == "channel" and "127.0.0.1:1" in str(e.value)


def test_token_file_of_the_deployment_toml_reaches_the_socketcand_client(tmp_path, monkeypatch):
    """[drivers.can] token_file: the builder's open_drives hands the file's token to the bus."""
    import drivers.can_drives as cd
    from firmware_py.system.builder import open_drives

    tok = tmp_path / "token"
    tok.write_text("deploy-token-1234\n")
    tok.chmod(0o600)
    monkeypatch.delenv("NNCTL_SOCKETCAND_TOKEN", raising=False)
    seen = {}

    class Spy:
        def __init__(self, **kw):
            seen.update(kw)

    monkeypatch.setattr(cd, "CanDriveSet", Spy)
    for token_line, want in (("", None), (f'token_file = "{tok}"\n', "deploy-token-1234")):
        with open(os.path.join(ROOT, "examples", "deploy.toml")) as f:
            text = f.read().replace("[drivers.can]\n", "[drivers.can]\n" + token_line, 1)
        cfg = parse_config(text, "deploy-test.toml")
        open_drives(cfg, None, None)
        assert seen["bus_kwargs"]["token"] == want
    bad = text.replace(str(tok), str(tmp_path / "missing"))
    with pytest.raises(ConfigError) as e:
        parse_config(bad, "deploy-test.toml")
    assert e.value.field == "drivers.can.token_file"
