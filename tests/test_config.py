"""Deployment config: named errors for every bad field, unknown keys refused, stability gates,
and a hypothesis fuzz (random malformed files never give anything but a ConfigError)."""
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.config import SCHEMA, load_config, parse_config
from firmware_py.errors import ConfigError

HERE = os.path.dirname(os.path.abspath(__file__))
EXAMPLE = os.path.join(HERE, "..", "examples", "deploy.toml")
MIN = '[robot]\nid = "r1"\n[controller]\nname = "rct1"\n'


def err(text):
    with pytest.raises(ConfigError) as e:
        parse_config(text)
    return e.value


def test_example_loads():
    c = load_config(EXAMPLE)
    assert c.robot.id == "puma560-lab1" and c.nn.eta == 0.0005 and c.warnings == ()
    assert c.safety_config().stale_hold == 2 and c.drivers_can.node_ids == (1, 2, 3)


def test_minimal_defaults():
    c = parse_config(MIN)
    assert c.controller.rate_hz == 200.0 and c.limits.tau_max == (300.0, 600.0, 300.0)
    assert c.limits.following_error_max == (1.0,) * 3    # firmware_py.limits: one table


@pytest.mark.parametrize("extra, field", [
    ("[nn]\neta = -1\n", "nn.eta"),
    ("[nn]\nalpha = 1.0\n", "nn.alpha"),
    ("[nn]\nn_hidden = 0\n", "nn.n_hidden"),
    ("[nn]\nn_hidden = 2.5\n", "nn.n_hidden"),
    ("[nn]\netaa = 0.1\n", "nn.etaa"),                 # unknown key: an error
    ("[bogus]\nx = 1\n", "bogus"),                    # unknown section
    ("[limits]\nq_min = [0, 0, 0]\nq_max = [0, 1, 1]\n", "limits.q_min[0]"),
    ("[limits]\ntau_max = [1, 2]\n", "limits.tau_max"),
    ("[limits]\nqd_max = [\"a\"]\n", "limits.qd_max[0]"),
    ("[drivers.can]\nnode_ids = [1, 2, 200]\n", "drivers.can.node_ids[2]"),
    ("[drivers.can]\nnode_ids = [1, 1, 2]\n", "drivers.can.node_ids"),
    ("[drivers.can]\nbitrate = 123\n", "drivers.can.bitrate"),
    ("[drivers.can]\nhost = \"0.0.0.0\"\n", "drivers.can.host"),
    ("[drivers.ft]\nbaud = 1234\n", "drivers.ft.baud"),
    ("[telemetry]\npath = \"x.txt\"\n", "telemetry.path"),
    ("[checkpoint]\nkeep = 0\n", "checkpoint.keep"),
    ("[calibration]\nfile = \"/nonexistent.json\"\n", "calibration.file"),
    ("[security]\nallow_remote = 1\n", "security.allow_remote"),
    ("[realtime]\npriority = 0\n", "realtime.priority"),
    ("[realtime]\ncpus = [-1]\n", "realtime.cpus[0]"),
    ("[realtime]\ncpus = []\n", "realtime.cpus"),
])
def test_named_errors(extra, field):
    e = err(MIN + extra)
    assert e.field == field, str(e)
    assert e.allowed


def test_required():
    assert err('[controller]\nname = "pd"\n').field == "robot"
    assert err('[robot]\nid = "x"\n[controller]\n').field == "controller.name"
    assert err('[robot]\nid = "bad id!"\n[controller]\nname = "pd"\n').field == "robot.id"
    assert err(MIN.replace("rct1", "nope")).field == "controller.name"


def test_syntax_and_encoding(tmp_path):
    assert err("[robot\nid=").field == "config"
    p = tmp_path / "x.toml"
    p.write_bytes(b"\xff\xfe[robot]")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.field == "config" and "UTF-8" in e.value.allowed
    with pytest.raises(ConfigError):
        load_config(tmp_path / "missing.toml")


def test_nn_stability_gate():
    e = err(MIN + "[nn]\neta = 0.6\nalpha = 0.9\nn_hidden = 6\n")   # bound 2*1.9/7 = 0.543
    assert e.field == "nn.eta" and "0.542857" in e.allowed
    c = parse_config(MIN + "[nn]\neta = 0.6\nallow_unstable = true\n")
    assert c.warnings and "forced" in c.warnings[0]


def test_force_stability_gate():
    base = "[force]\nm = 1.0\nb = 200.0\nke = 10000.0\nlam = 0.005\n"
    assert parse_config(MIN + base + "eta = 0.3\n").force.eta == 0.3
    e = err(MIN + base + "eta = 0.9\n")
    assert e.field == "force.eta" and "allow_unstable" in e.allowed
    # inside the ideal sampled loop's interval (0.62) but not the loop that runs (0.46)
    e = err(MIN + base + "eta = 0.5\n")
    assert e.field == "force.eta" and "the loop that runs" in e.allowed
    e = err(MIN + base.replace("200.0", "440.0") + "eta = 0.3\n")
    assert e.field == "force.m"
    assert parse_config(MIN + base + "eta = 0.9\nallow_unstable = true\n").warnings


def test_calibration_file(tmp_path):
    p = tmp_path / "cal.json"
    p.write_text('{"counts_per_rad": [41722, 41722, 41722]}')
    assert parse_config(MIN + f'[calibration]\nfile = "{p}"\n').calibration.file == str(p)
    p.write_text('{"bogus": 1}')
    assert err(MIN + f'[calibration]\nfile = "{p}"\n').field.startswith("calibration")
    p.write_text('not json')
    assert err(MIN + f'[calibration]\nfile = "{p}"\n').field == "calibration.file"


# ------------------------------------------------------------------------------- fuzzing
def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        r = repr(v)
        return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(r, r)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return '"?"'


scalars = st.one_of(st.booleans(), st.integers(-10**20, 10**20),
                    st.floats(allow_nan=True, allow_infinity=True),
                    st.text(st.characters(blacklist_categories=("Cs",)), max_size=12))
values = st.one_of(scalars, st.lists(scalars, max_size=5))
keys = st.one_of(st.sampled_from(sorted({k for s in SCHEMA.values() for k in s})),
                 st.from_regex(r"[a-z_]{1,8}", fullmatch=True))
sections = st.one_of(st.sampled_from(list(SCHEMA)), st.from_regex(r"[a-z]{1,6}", fullmatch=True))
docs = st.dictionaries(sections, st.dictionaries(keys, values, max_size=6), max_size=6)


def _render(doc):
    out = []
    for sec, body in doc.items():
        out.append(f"[{sec}]")
        out += [f"{k} = {_toml_value(v)}" for k, v in body.items()]
    return "\n".join(out) + "\n"


FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))


@FUZZ
@given(docs)
def test_fuzz_structured(doc):
    text = _render(doc)
    if "robot" in doc or "controller" in doc:
        text = MIN + text if "robot" not in doc and "controller" not in doc else text
    try:
        parse_config(text)
    except ConfigError as e:
        assert e.field and e.allowed


@FUZZ
@given(st.text(max_size=200))
def test_fuzz_text(text):
    try:
        parse_config(text)
    except ConfigError as e:
        assert e.field


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_bytes(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("fz") / "c.toml"
    p.write_bytes(data)
    try:
        load_config(p)
    except ConfigError as e:
        assert e.field


@FUZZ
@given(st.sampled_from(sorted((s, k) for s in SCHEMA for k in SCHEMA[s])), values)
def test_fuzz_each_key(sk, v):
    sec, k = sk
    head = MIN if sec not in ("robot", "controller") else \
        ('[controller]\nname = "pd"\n' if sec == "robot" else '[robot]\nid = "r"\n')
    text = head + f"[{sec}]\n{k} = {_toml_value(v)}\n"
    if sec == "robot" and k != "id":
        text += 'id = "r"\n'
    if sec == "controller" and k != "name":
        text += 'name = "pd"\n'
    try:
        parse_config(text)
    except ConfigError as e:
        # a rate the bus cannot carry is the bus-load cross check's (it names the bus and the rate)
        cross = sec == "controller" and k == "rate_hz" and e.field == "drivers.can"
        assert e.field.startswith(sec) or e.field == "config" or cross, (e.field, text)


MIN_PD = '[robot]\nid = "r1"\n[controller]\nname = "pd"\n'


def test_limits_and_recovery_reach_the_safety_config():
    c = parse_config(MIN_PD + "[limits]\nforce_frozen_frames = 0\nencoder_jump_margin = 0.1\n"
                     "[recovery]\nresume = false\nblend_s = 0.25\nfresh_cycles = 7\n")
    s = c.safety_config()
    assert (s.force_frozen_frames, s.encoder_jump_margin, s.resume, s.resume_blend_s,
            s.resume_fresh_cycles) == (0, 0.1, False, 0.25, 7)
    assert parse_config(MIN_PD).safety_config().resume            # deployment default: resume


@pytest.mark.parametrize("extra,field", [
    ("[recovery]\nblend_s = -1\n", "recovery.blend_s"),
    ("[recovery]\nresume = 1\n", "recovery.resume"),
    ("[limits]\nforce_hold_max = 1.5\n", "limits.force_hold_max"),
    ("[faults]\nscenario = \"/nonexistent.toml\"\n", "faults.scenario"),
    ("[drivers.can]\ninterface = \"virtual\"\nattach = true\n", "drivers.can.attach"),
    ("[drivers.can]\ninterface = \"socketcan\"\n", "drivers.can.interface"),
    ("[drivers.can]\nsync_at = \"later\"\n", "drivers.can.sync_at"),
])
def test_new_keys_are_named_errors(extra, field):
    with pytest.raises(ConfigError) as e:
        parse_config(MIN_PD + extra).hil_options()
    assert e.value.field == field


def test_hil_options_from_the_example():
    o = load_config(EXAMPLE).hil_options()
    assert (o["controller"], o["trajectory"], o["transport"], o["rate"]) == \
        ("rct1", "circle", "socketcand", 200.0)
    assert o["options"] == {"eta": 0.0005} and "channel" not in o       # starts the emulator
    assert parse_config(MIN_PD + "[nn]\neta = 0.001\n").hil_options().get("options") is None  # pd
    a = parse_config(MIN_PD + "[drivers.can]\nattach = true\nport = 1234\n").hil_options()
    assert a["channel"] == "127.0.0.1:1234"


def test_cli_config_bad_file_is_exit_2(tmp_path, capsys):
    from nnctl.main import main

    p = tmp_path / "d.toml"
    p.write_text(MIN_PD + "[recovery]\nmax_resumes = -3\n")
    assert main(["hil", "--config", str(p)]) == 2
    assert "recovery.max_resumes" in capsys.readouterr().err


def test_realtime_section_reaches_the_loop_settings():
    c = parse_config(MIN + "[realtime]\npriority = 45\ncpus = [1]\n")
    rt = c.sections.get("realtime")
    assert rt.priority == 45 and rt.cpus == (1,)
    assert parse_config(MIN).sections.get("realtime") is None or \
        parse_config(MIN).sections.get("realtime").priority == 20


def test_output_and_input_paths_are_checked_at_load(tmp_path):
    """A directory, FIFO or device as an output path fails validation (it used to pass and
    fail at the end of the run); inputs must be regular files (a FIFO never blocks the load)."""
    fifo = tmp_path / "p.toml"
    os.mkfifo(fifo)
    d = tmp_path / "d.npz"
    d.mkdir()
    (tmp_path / "run.csv").mkdir()
    for extra, field in ((f'[checkpoint]\npath = "{d}"\n', "checkpoint.path"),
                         (f'[checkpoint]\npath = "{tmp_path}/nn.npz"\nfallback_path = '
                          f'"{tmp_path}/nn.npz"\n', "checkpoint.fallback_path"),
                         (f'[checkpoint]\nfallback_path = "{d}"\n', "checkpoint.fallback_path"),
                         (f'[telemetry]\npath = "{tmp_path}/run.csv"\n', "telemetry.path"),
                         (f'[telemetry]\npath = "{tmp_path}/none/run.csv"\n', "telemetry.path"),
                         ('[telemetry]\ncapacity = 16777216\n', "telemetry.capacity"),
                         (f'[faults]\nscenario = "{fifo}"\n', "faults.scenario")):
        e = err(MIN + extra)
        assert e.field == field, (extra, str(e))
    cfg = load_config_text(tmp_path, MIN + f'[checkpoint]\npath = "{tmp_path}/nn.npz"\n')
    assert cfg.sections["checkpoint"].fallback_path is None


def load_config_text(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return load_config(p)


def test_deeply_nested_toml_is_a_named_error(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_config_text(tmp_path, "a = " + "[" * 5000 + "]" * 5000 + "\n")
    assert e.value.field == "config"


def test_sync_at_auto_is_write_above_500_hz():
    """[drivers.can] sync_at: auto (the default) sends the SYNC at read up to 500 Hz and right
    after the cycle's RPDOs above it; read / write are kept as given."""
    from drivers.canopen_config import default_sync_at

    assert parse_config(MIN_PD).sections["drivers.can"].sync_at == "auto"
    assert [default_sync_at(r) for r in (200.0, 500.0, 501.0, 1000.0)] == \
        ["read", "read", "write", "write"]
    assert default_sync_at(1000.0, "read") == "read" and default_sync_at(200.0, "write") == "write"
    c = parse_config(MIN_PD + "[drivers.can]\nsync_at = \"write\"\n")
    assert c.sections["drivers.can"].sync_at == "write"


@pytest.mark.parametrize("rate,sync_at,timeout", [(200.0, "read", 0.8 * 0.005),
                                                  (1000.0, "write", 0.5 * 0.001)])
def test_the_drive_set_the_builder_opens_at_a_rate(rate, sync_at, timeout):
    """builder.open_drives: the SYNC at read with a 0.8 T read deadline up to 500 Hz; above
    it right after the RPDOs, a late TPDO set waited for up to 0.5 T."""
    import time

    from firmware_py.system import builder

    cfg = parse_config(MIN_PD.replace("[controller]", f"[controller]\nrate_hz = {rate}") +
                       "[drivers.can]\ninterface = \"virtual\"\nchannel = \"t-open-drives\"\n")
    ds = builder.open_drives(cfg, time.monotonic, None)
    try:
        assert ds.sync_at == sync_at and ds.read_timeout == pytest.approx(timeout)
    finally:
        ds.close()
