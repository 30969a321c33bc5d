"""Contact environments, stiffness profiles, the force-sensor model and the plant's contact hook."""
import math

import numpy as np
import pytest

from firmware_py.errors import ConfigError
from firmware_py.model import RobotModel, true_robot
from hil.environment import (PROFILES, Environment, profile_7_43, profile_7_85, profile_7_93,
                             profile_8_45)
from hil.force_sensor_model import ForceSensorModel
from hil.plant import Plant


def test_flat_wall_contact_and_no_contact():
    env = Environment("flat", 1000.0)
    fe, F = env.force([0.54, 0.0, 0.5])
    assert fe == 0.0 and np.all(F == 0.0)
    fe, F = env.force([0.555, 0.1, 0.4])
    assert fe == pytest.approx(5.0)
    assert F == pytest.approx([5.0, 0.0, 0.0])
    # exactly on the surface: no force (the transition is continuous)
    assert env.force([0.55, 0.0, 0.5])[0] == 0.0


def test_contact_damping_pushes_never_pulls():
    env = Environment("flat", 1000.0, be=100.0)
    assert env.force([0.551, 0, 0.5], [0.1, 0, 0])[0] == pytest.approx(1.0 + 10.0)
    # leaving the surface fast: damping would pull; the surface only pushes
    assert env.force([0.551, 0, 0.5], [-0.5, 0, 0])[0] == 0.0


def test_tilted_plane_normal_is_45_degrees():
    env = Environment("tilted", 2000.0)
    n = env.normal
    assert n @ np.array([1.0, 0, 0]) == pytest.approx(math.cos(math.pi / 4))
    x = env.p0 + 0.003 * n + 0.1 * env.tangent
    fe, F = env.force(x)
    assert fe == pytest.approx(6.0)
    assert F == pytest.approx(6.0 * n)
    assert abs(F[0]) == pytest.approx(abs(F[2]))


def test_crack_is_a_triangle_0_02_m_deep():
    env = Environment("crack", 1e4)
    assert env.offset(0.0) == pytest.approx(0.02)
    assert env.offset(0.05) == pytest.approx(0.01)
    assert env.offset(0.2) == 0.0 and env.offset(-0.1) == 0.0
    # inside the crack a point on the nominal plane is off the surface
    assert env.force([0.56, 0.0, 0.5])[0] == 0.0
    assert env.force([0.575, 0.0, 0.5])[0] == pytest.approx(1e4 * 0.005)


def test_sine_surface_profile():
    env = Environment("sine", 1e4, amplitude=0.01, wavelength=0.2)
    assert env.offset(0.05) == pytest.approx(0.01)
    assert env.offset(0.15) == pytest.approx(-0.01)
    assert env.force([0.545, 0.15, 0.5])[0] == pytest.approx(1e4 * 0.005)


def test_stiffness_profiles_follow_the_thesis():
    assert profile_7_43(1.0) == 1000.0
    assert profile_7_43(4.0 - 1e-9) == pytest.approx(10000.0, rel=1e-4)
    assert profile_7_43(4.5) == pytest.approx(10000.0 + 1000.0 * math.sin(math.pi * 4.5))
    assert [profile_7_85(t) for t in (1, 3, 5, 7)] == [5e4, 1e5, 5e4, 1e5]
    assert profile_7_93(5.9) == 5e4 and profile_7_93(6.0) == 1e5
    assert profile_8_45(2.9) == 4e4 and profile_8_45(3.0) == 8e4
    env = Environment("flat", "8.45")
    env.prepare(3.5)
    assert env.force([0.551, 0, 0.5])[0] == pytest.approx(80.0)
    assert set(PROFILES) == {"7.43", "7.85", "7.93", "8.45"}


@pytest.mark.parametrize("ke", [0.0, -5.0, float("nan"), "7.99"])
def test_bad_stiffness_is_a_named_error(ke):
    with pytest.raises(ConfigError) as exc:
        Environment("flat", ke)
    assert exc.value.field == "ke"


def test_unknown_surface_and_unreachable_surface():
    with pytest.raises(ConfigError) as exc:
        Environment("cylinder", 1000.0)
    assert exc.value.field == "environment"
    far = Environment("flat", 1000.0, p0=(1.5, 0.0, 0.5))
    with pytest.raises(ConfigError) as exc:
        far.check_reachable()
    assert exc.value.field == "environment"


def test_force_sensor_noise_is_bounded_zero_mean_and_seeded():
    s = ForceSensorModel(noise_pct=0.05, bias=(0.2, 0.0, 0.0), seed=3)
    w = np.zeros(6)
    vals = np.array([s.sample([10.0, 0.0, 0.0], w)[0] for _ in range(4000)])
    assert np.all(np.abs(vals - 10.2) <= 0.5 + 1e-12)
    assert abs(vals.mean() - 10.2) < 0.02
    s2 = ForceSensorModel(noise_pct=0.05, bias=(0.2, 0.0, 0.0), seed=3)
    assert s2.sample([10.0, 0.0, 0.0], np.zeros(6))[0] == vals[0]
    with pytest.raises(ConfigError):
        ForceSensorModel(noise_pct=-0.1)


def test_plant_integrates_stiff_contact_inside_the_substeps():
    """A tool pressed with a constant 20 N against a 1e5 N/m wall settles at 20 N, stably."""
    m = RobotModel(true_robot())
    env = Environment("flat", 1e5)
    q0 = m.ik([0.545, 0.0, 0.5])
    p = Plant(true_robot(), 0.005, q0=q0, contact=env)
    fe = []
    for _ in range(600):
        p.command(m.gravity(p.q) + m.jacobian(p.q).T @ np.array([20.0, 0, 0]) - 30 * p.qd)
        p.advance()
        fe.append(p.fe)
    assert np.all(np.isfinite(fe))
    assert fe[-1] == pytest.approx(20.0, rel=1e-3)
    assert p.f_contact == pytest.approx([p.fe, 0.0, 0.0])


def test_plant_without_contact_is_unchanged():
    m = RobotModel(true_robot())
    q0 = m.ik([0.5, 0.0, 0.5])
    a, b = Plant(true_robot(), 0.005, q0=q0), Plant(true_robot(), 0.005, q0=q0,
                                                      contact=Environment("flat", 1e4))
    for _ in range(50):
        tau = m.gravity(a.q)
        a.command(tau)
        b.command(tau)
        a.advance()
        b.advance()
    assert np.array_equal(a.x, b.x)     # never touched the wall at x = 0.55
