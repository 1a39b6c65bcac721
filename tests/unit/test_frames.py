"""NED/FRD (MAVLink) <-> ENU/FLU (the paper): every sign pinned, round trips by hypothesis."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavguide.link import frames
from mavguide.link.frames import (
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
    VelocitySetpoint,
    body_velocity_from_inertial,
    command_to_body_ned,
    command_to_local_ned,
    enu_to_ned,
    inertial_velocity_from_body,
    ned_to_enu,
    setpoint_to_command,
    state_from_mavlink,
    state_to_mavlink,
    unwrap_to,
    wrap_angle,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)

SETTINGS = settings(max_examples=50, deadline=None)
finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False, allow_infinity=False)
angle = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)
vec4 = st.tuples(finite, finite, finite, finite)


def _same_angle(a: float, b: float, tol: float = 1e-9) -> bool:
    """a ≡ b (mod 2π)."""
    return abs(math.remainder(a - b, 2.0 * math.pi)) <= tol


# ----------------------------------------------------------------------------- yaw conventions


def test_facing_north_in_ned_is_half_pi_in_enu() -> None:
    assert yaw_ned_to_enu(0.0) == pytest.approx(math.pi / 2)


def test_facing_east_in_ned_is_zero_in_enu() -> None:
    # MAVLink yaw +π/2 = east (clockwise from north); paper ψ = 0 is east
    assert yaw_ned_to_enu(math.pi / 2) == pytest.approx(0.0, abs=1e-15)


def test_facing_west_and_south() -> None:
    assert _same_angle(yaw_ned_to_enu(-math.pi / 2), math.pi)  # west
    assert _same_angle(yaw_ned_to_enu(math.pi), -math.pi / 2)  # south


def test_enu_yaw_to_ned_north() -> None:
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0, abs=1e-15)


@SETTINGS
@given(angle)
def test_yaw_maps_are_inverse(yaw_ned: float) -> None:
    back = yaw_enu_to_ned(yaw_ned_to_enu(yaw_ned))
    assert _same_angle(back, yaw_ned)
    assert -math.pi < back <= math.pi


# ----------------------------------------------------------------------------- inertial vectors


def test_ned_to_enu_axes() -> None:
    # 1 m north, 2 m east, 3 m down -> 2 m east, 1 m north, −3 m up
    np.testing.assert_array_equal(ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])


def test_altitude_is_negative_down() -> None:
    # a vehicle 5 m above home: NED z = −5, ENU z = +5
    assert ned_to_enu([0.0, 0.0, -5.0])[2] == 5.0
    assert enu_to_ned([0.0, 0.0, 5.0])[2] == -5.0


@SETTINGS
@given(vec3)
def test_inertial_map_is_involution(v: tuple[float, float, float]) -> None:
    np.testing.assert_array_equal(enu_to_ned(ned_to_enu(v)), np.asarray(v))


# ----------------------------------------------------------------------------- body <-> inertial


def test_body_forward_facing_north_moves_north() -> None:
    vel = inertial_velocity_from_body([1.0, 0.0, 0.0], math.pi / 2)
    np.testing.assert_allclose(vel, [0.0, 1.0, 0.0], atol=1e-15)


def test_body_left_facing_east_moves_north() -> None:
    # FLU: v is to the left; facing east, left is north
    vel = inertial_velocity_from_body([0.0, 1.0, 0.0], 0.0)
    np.testing.assert_allclose(vel, [0.0, 1.0, 0.0], atol=1e-15)


@SETTINGS
@given(vec3, angle)
def test_body_inertial_round_trip(v: tuple[float, float, float], psi: float) -> None:
    back = body_velocity_from_inertial(inertial_velocity_from_body(v, psi), psi)
    np.testing.assert_allclose(back, v, atol=1e-9)


@SETTINGS
@given(vec3, angle)
def test_inertial_from_body_is_paper_rotation(v: tuple[float, float, float], psi: float) -> None:
    from mavguide.control.model import rotation

    expected = rotation(psi, np) @ np.array([v[0], v[1], v[2], 0.0])
    np.testing.assert_allclose(inertial_velocity_from_body(v, psi), expected[:3], atol=1e-12)


# ----------------------------------------------------------------------------- states


def test_state_from_mavlink_signs() -> None:
    # at 2 m altitude, 1 m north, 3 m east; facing east; flying east at 1.5 m/s and climbing at
    # 0.5 m/s; yawing clockwise from above at 0.2 rad/s
    x = state_from_mavlink([1.0, 3.0, -2.0], [0.0, 1.5, -0.5], math.pi / 2, 0.2)
    np.testing.assert_allclose(x[:3], [3.0, 1.0, 2.0], atol=1e-15)
    assert x[3] == pytest.approx(0.0, abs=1e-15)  # ψ = 0: east
    np.testing.assert_allclose(x[4:7], [1.5, 0.0, 0.5], atol=1e-12)  # forward, no lateral, up
    assert x[7] == pytest.approx(-0.2)  # clockwise (NED +) is negative r in ENU


def test_state_from_mavlink_lateral_sign() -> None:
    # facing north, moving east: east is to the right, so v (left +) is negative
    x = state_from_mavlink([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 0.0, 0.0)
    assert x[3] == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(x[4:7], [0.0, -1.0, 0.0], atol=1e-12)


@SETTINGS
@given(vec3, vec3, angle, finite)
def test_state_mavlink_round_trip_from_ned(
    pos: tuple[float, float, float], vel: tuple[float, float, float], yaw: float, yawspeed: float
) -> None:
    k = state_to_mavlink(state_from_mavlink(pos, vel, yaw, yawspeed))
    np.testing.assert_allclose(k.pos_ned_m, pos, atol=1e-12)
    np.testing.assert_allclose(k.vel_ned_m_s, vel, atol=1e-9)
    assert _same_angle(k.yaw_ned_rad, yaw)
    assert k.yawspeed_frd_rad_s == yawspeed


@SETTINGS
@given(st.tuples(finite, finite, finite, angle, finite, finite, finite, finite))
def test_state_mavlink_round_trip_from_enu(x: tuple[float, ...]) -> None:
    k = state_to_mavlink(x)
    back = state_from_mavlink(k.pos_ned_m, k.vel_ned_m_s, k.yaw_ned_rad, k.yawspeed_frd_rad_s)
    xa = np.asarray(x)
    np.testing.assert_allclose(back[[0, 1, 2, 4, 5, 6, 7]], xa[[0, 1, 2, 4, 5, 6, 7]], atol=1e-9)
    assert _same_angle(back[3], xa[3])


# ----------------------------------------------------------------------------- commands


def test_body_forward_facing_east_gives_positive_east_in_local_ned() -> None:
    sp = command_to_local_ned([1.0, 0.0, 0.0, 0.0], 0.0)  # ψ = 0: facing east
    assert sp.frame == MAV_FRAME_LOCAL_NED
    assert sp.vy == pytest.approx(1.0)  # v_E
    assert sp.vx == pytest.approx(0.0, abs=1e-15)  # v_N


def test_body_forward_facing_north_gives_positive_north_in_local_ned() -> None:
    sp = command_to_local_ned([1.0, 0.0, 0.0, 0.0], math.pi / 2)
    assert sp.vx == pytest.approx(1.0)
    assert sp.vy == pytest.approx(0.0, abs=1e-15)


def test_body_left_facing_east_gives_north_in_local_ned() -> None:
    sp = command_to_local_ned([0.0, 1.0, 0.0, 0.0], 0.0)
    assert sp.vx == pytest.approx(1.0)
    assert sp.vy == pytest.approx(0.0, abs=1e-15)


def test_local_ned_up_and_yaw_rate_signs() -> None:
    sp = command_to_local_ned([0.0, 0.0, 0.7, 0.3], 1.0)
    assert sp.vz == pytest.approx(-0.7)  # up is negative down
    assert sp.yaw_rate == pytest.approx(-0.3)  # CCW (ENU +) is negative in NED


def test_body_ned_setpoint_signs() -> None:
    sp = command_to_body_ned([0.4, 0.5, 0.6, 0.7])
    assert sp.frame == MAV_FRAME_BODY_NED
    assert sp == VelocitySetpoint(MAV_FRAME_BODY_NED, 0.4, -0.5, -0.6, -0.7)  # left is −y in FRD


@SETTINGS
@given(vec4, angle)
def test_local_ned_command_round_trip(u: tuple[float, float, float, float], psi: float) -> None:
    back = setpoint_to_command(command_to_local_ned(u, psi), psi)
    np.testing.assert_allclose(back, u, atol=1e-9)


@SETTINGS
@given(vec4, angle)
def test_body_ned_command_round_trip(u: tuple[float, float, float, float], psi: float) -> None:
    # the body frame does not depend on the yaw the vehicle has
    back = setpoint_to_command(command_to_body_ned(u), psi)
    np.testing.assert_allclose(back, u, atol=0)


@SETTINGS
@given(vec4, angle)
def test_local_and_body_commands_are_the_same_motion(
    u: tuple[float, float, float, float], psi: float
) -> None:
    """Both setpoint frames make the vehicle move with the same inertial ENU velocity."""
    loc = command_to_local_ned(u, psi)
    vel_from_local = ned_to_enu([loc.vx, loc.vy, loc.vz])
    vel_from_body = inertial_velocity_from_body(u[:3], psi)
    np.testing.assert_allclose(vel_from_local, vel_from_body, atol=1e-9)
    assert loc.yaw_rate == command_to_body_ned(u).yaw_rate


def test_offset_frames_accepted_and_unknown_rejected() -> None:
    np.testing.assert_array_equal(
        setpoint_to_command(VelocitySetpoint(9, 1.0, 2.0, 3.0, 4.0), 0.3), [1.0, -2.0, -3.0, -4.0]
    )
    np.testing.assert_allclose(
        setpoint_to_command(VelocitySetpoint(7, 0.0, 1.0, 0.0, 0.0), 0.0), [1.0, 0.0, 0.0, 0.0], atol=1e-15
    )
    with pytest.raises(ValueError, match="MAV_FRAME 12"):
        setpoint_to_command(VelocitySetpoint(12, 0.0, 0.0, 0.0, 0.0), 0.0)


# ----------------------------------------------------------------------------- wrap / unwrap


@pytest.mark.parametrize(
    ("a", "expected"),
    [
        (0.0, 0.0),
        (math.pi, math.pi),
        (-math.pi, math.pi),  # the closed end is +π
        (3 * math.pi / 2, -math.pi / 2),
        (-3 * math.pi / 2, math.pi / 2),
        (2 * math.pi, 0.0),
        (7.0, 7.0 - 2 * math.pi),
    ],
)
def test_wrap_angle_values(a: float, expected: float) -> None:
    assert wrap_angle(a) == pytest.approx(expected, abs=1e-12)


@SETTINGS
@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_wrap_angle_congruent_and_bounded(a: float) -> None:
    w = wrap_angle(a)
    assert isinstance(w, float)
    assert -math.pi < w <= math.pi
    assert _same_angle(w, a, tol=1e-9)


def test_wrap_angle_half_open_just_above_pi() -> None:
    """Regression (fixed in 084a8d6): np.mod(π − a, 2π) rounded up to 2π and gave −π."""
    a = float(np.nextafter(math.pi, 4.0))
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi


def test_wrap_angle_array() -> None:
    out = wrap_angle(np.array([0.0, 4.0, -4.0]))
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, [0.0, 4.0 - 2 * math.pi, -4.0 + 2 * math.pi])


@SETTINGS
@given(angle, angle)
def test_unwrap_to_nearest_branch(a: float, near: float) -> None:
    u = unwrap_to(a, near)
    assert _same_angle(u, a)
    assert abs(u - near) <= math.pi + 1e-12


def test_unwrap_to_continues_across_pi() -> None:
    assert unwrap_to(-3.1, 3.1) == pytest.approx(-3.1 + 2 * math.pi)
    assert unwrap_to(3.1, -3.1) == pytest.approx(3.1 - 2 * math.pi)
    assert unwrap_to(0.1, 4 * math.pi) == pytest.approx(0.1 + 4 * math.pi)


def test_module_exports_are_real() -> None:
    for name in frames.__all__:
        assert hasattr(frames, name), name


def test_float_wrap_and_state_are_the_array_forms() -> None:
    """The daemon's per-sample fast paths against the array forms they replace on its path:
    wrap_angle_float is wrap_angle bitwise (the same remainder and fold, edge values included);
    state_from_mavlink_fields is state_from_mavlink to the last bit of numpy's cos/sin against
    libm's (bitwise where they agree, as on this project's machines)."""
    rng = np.random.default_rng(22)
    edges = [0.0, -0.0, math.pi, -math.pi, 2 * math.pi, -2 * math.pi, math.pi / 2, 1e-300, -1e-17,
             math.nextafter(math.pi, 4.0), math.nextafter(-math.pi, -4.0), 7 * math.pi, 1e6, -1e6]
    for a in [*edges, *rng.uniform(-20, 20, 2000).tolist()]:
        got, want = frames.wrap_angle_float(a), wrap_angle(a)
        assert got == want, a
        assert math.copysign(1, got) == math.copysign(1, want), a
    worst = 0.0
    for _ in range(2000):
        pos, vel = rng.uniform(-50, 50, 3), rng.uniform(-5, 5, 3)
        yaw, rate = float(rng.choice([*edges[:8], *rng.uniform(-4, 4, 4)])), float(rng.uniform(-2, 2))
        got = np.array(frames.state_from_mavlink_fields(*pos.tolist(), *vel.tolist(), yaw, rate))
        want = state_from_mavlink(pos, vel, yaw, rate)
        if np.cos(want[3]) == math.cos(want[3]) and np.sin(want[3]) == math.sin(want[3]):
            np.testing.assert_array_equal(got, want)
        worst = max(worst, float(np.max(np.abs(got - want))))
    assert worst <= 1e-14
