"""The 8.2.6 scenarios' world conditions (issue 17): ``firmware`` (as published) and ``thesis``
(hil/scenarios.py ``get(name, conditions)``; docs/hil.md "The thesis's bands"). Short runs: the
chosen reading puts both figures' overshoot inside the thesis's band where the firmware world
does not, and the sheet's settling stays outside it because of the arm's Coulomb friction (the
measured reason, not the world)."""
from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from firmware_py.errors import ConfigError
from hil import scenarios as scn
from hil.force_hil import THESIS_BANDS, ForceSetup, run_scenario_hil

#: the fields a world condition may change (the controller, impedance, eta, f_d, path stay)
WORLD_FIELDS = {"ke", "be", "standoff", "location_error", "conditions", "world"}


def _band(key, v):
    lo, hi = THESIS_BANDS[key]
    return lo <= v <= hi


def test_firmware_conditions_are_the_published_scenarios():
    for name, sc in scn.SCENARIOS.items():
        assert scn.get(name) is sc and scn.get(name, "firmware") is sc
        assert sc.conditions == "firmware"


def test_thesis_conditions_change_only_the_world():
    for name, sc in scn.SCENARIOS.items():
        th = scn.get(name, "thesis")
        assert th.conditions == "thesis" and th.world
        a, b = dataclasses.asdict(sc), dataclasses.asdict(th)
        changed = {k for k in a if a[k] != b[k]}
        assert changed and changed <= WORLD_FIELDS, (name, changed)
    # the readings, from their physical arguments (docs/hil.md)
    assert scn.get("fig-8.15", "thesis").ke == 4.0e4            # low end of 8.2.5's 4e4-8e4
    sag = 1.0 - math.sqrt(1.0 - 0.125 ** 2)                      # R = 1 m, +-12.5 cm
    assert scn.sheet_sag() == pytest.approx(sag) and sag == pytest.approx(7.843e-3, abs=1e-6)
    th = scn.get("fig-8.16", "thesis")
    assert th.standoff == th.location_error == pytest.approx(scn.JOG_ERROR + sag)
    assert th.ke == scn.SCENARIOS["fig-8.16"].ke


def test_thesis_conditions_reach_the_emulator_and_the_report():
    s = ForceSetup("fig-8.15", conditions="thesis")
    argv = s.emulator_argv()
    assert float(argv[argv.index("--contact-ke") + 1]) == 4.0e4
    s16 = ForceSetup("fig-8.16", conditions="thesis")
    z = scn.contact_height(s16.scenario)
    assert s16.start[2] == pytest.approx(z + scn.JOG_ERROR + scn.sheet_sag())
    assert s16.ze_hat == pytest.approx(z - scn.JOG_ERROR - scn.sheet_sag())


def test_bad_conditions_name_the_field():
    with pytest.raises(ConfigError) as e:
        scn.get("fig-8.15", "lab")
    assert e.value.field == "conditions"
    with pytest.raises(ConfigError) as e:
        run_scenario_hil("fig-8.15", conditions="lab")
    assert e.value.field == "conditions"
    for argv in (["--scenario", "fig-8.15", "--conditions", "lab"],
                 ["--controller", "pd", "--trajectory", "circle", "--conditions", "thesis"]):
        r = subprocess.run([sys.executable, "-m", "nnctl", "hil", *argv], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 2 and "conditions" in r.stderr and "Traceback" not in r.stderr


def test_loop_modes_are_the_exact_sampled_loop():
    """The report's modes: the stiff flat contact's pair decays at ~25/s (5 % in ~0.12 s), the
    Omega integrator at -eta / lambda; the sheet's Omega pair at ~ -3/s."""
    m15 = scn.loop_modes(scn.get("fig-8.15", "thesis"))
    s = np.array([complex(a, b) for a, b in m15["modes_per_s"]])
    assert s[0].real == pytest.approx(-0.001 / 0.005, rel=0.05)
    pair = s[np.abs(s.imag) > 1.0][0]
    assert 20.0 < -pair.real < 30.0
    m16 = scn.loop_modes(scn.get("fig-8.16", "thesis"))
    s16 = np.array([complex(a, b) for a, b in m16["modes_per_s"]])
    assert 2.0 < -s16[0].real < 4.0 and s16[0].imag > 3.0
    assert all(v.real < 0 for v in s) and all(v.real < 0 for v in s16)


def _short(monkeypatch, name, **kw):
    sc = dataclasses.replace(scn.SCENARIOS[name], **kw)
    monkeypatch.setitem(scn.SCENARIOS, name, sc)


@pytest.mark.parametrize("name", ["fig-8.15", "fig-8.16"])
def test_thesis_reading_puts_the_overshoot_in_band(monkeypatch, name):
    """Offline (plant + memory drivers, the same executive and raic), approach + a 2 s move: the
    thesis world's overshoot is inside 45-75 %, the firmware world's is not (fig-8.15 above,
    fig-8.16 below)."""
    from lab.force_scenarios import simulate_scenario

    _short(monkeypatch, name, move_s=2.0, blend_s=0.5, hold_s=0.2)
    th = simulate_scenario(name, conditions="thesis")["force"]["overshoot_pct"]
    fw = simulate_scenario(name, conditions="firmware")["force"]["overshoot_pct"]
    assert _band("overshoot_pct", th), th
    assert not _band("overshoot_pct", fw), fw
    assert (fw > THESIS_BANDS["overshoot_pct"][1]) == (name == "fig-8.15")


def test_sheet_settling_is_set_by_the_coulomb_friction(monkeypatch):
    """fig-8.16, thesis world, 5 s at rest before the move: the force hunts (a stick-slip limit
    cycle of Omega at eta = 0.02 and the time-delay loop against the joints' 5 N m Coulomb
    friction, +-2.3 N) and never settles to +-5 % while the arm stands (None) - in the full
    scenario it settles only once the move has broken the stick; the same run without Coulomb
    friction settles inside 1.4 s (the linear loop's Omega pair decays at ~3/s)."""
    from lab.force_scenarios import simulate_scenario

    _short(monkeypatch, "fig-8.16", approach_s=5.0, move_s=1.0, blend_s=0.3, hold_s=0.2)
    with_f = simulate_scenario("fig-8.16", conditions="thesis")["force"]["settling_s"]
    without = simulate_scenario("fig-8.16", conditions="thesis", coulomb=0.0)["force"]["settling_s"]
    assert with_f is None or with_f > THESIS_BANDS["settling_s"][1], with_f
    assert without is not None and without < THESIS_BANDS["settling_s"][0], without


def test_thesis_conditions_lockstep_hil(monkeypatch):
    """fig-8.15 under the thesis condition through the emulator process (lockstep, socketcand),
    shortened: the emulator holds the thesis's k_e, the report says which world ran, and the
    measured overshoot is inside the band."""
    _short(monkeypatch, "fig-8.15", approach_s=1.5, move_s=1.0, blend_s=0.3, hold_s=0.2)
    r = run_scenario_hil("fig-8.15", clock="lockstep", conditions="thesis")
    assert "safe_stop" not in r
    assert r["conditions"] == "thesis" and r["world"]["ke_n_per_m"] == 4.0e4
    assert r["hidden"]["ke_n_per_m"] == 4.0e4
    assert r["thesis_bands"]["overshoot_pct"]["inside"], r["force"]["overshoot_pct"]
    assert r["stability"]["loop_modes"]["modes_per_s"]
