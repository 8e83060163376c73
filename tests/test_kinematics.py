"""Kinematic angles exactly as DESIGN.md defines them, and their inverse."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flytrack.kinematics import (
    angle_of_attack,
    body_angles,
    body_quaternion,
    level_frame,
    pose_kinematics,
    stroke_plane_axes,
    wing_angles,
    wing_quaternion,
    wing_vectors,
)
from flytrack.model import make_state

from helpers import same_rotation

deg = np.deg2rad
sides = st.sampled_from(["left_wing", "right_wing"])


@given(sides, st.floats(-89, 89), st.floats(-89, 89), st.floats(-179.9, 179.9))
def test_wing_angles_round_trip(side, theta, phi, psi):
    q = wing_quaternion(deg(theta), deg(phi), deg(psi), side)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    back = np.rad2deg(wing_angles(q, side))
    assert np.allclose(back, [theta, phi, psi], atol=1e-7)


@given(sides, st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2))
def test_pose_to_wing_angles_to_pose(side, q):
    q = np.array(q) / np.linalg.norm(q)
    u, _ = wing_vectors(q, side)
    sign = 1.0 if side == "right_wing" else -1.0
    if sign * u[1] < 1e-3 or abs(u @ stroke_plane_axes()[2]) > 0.999:
        return  # the angles are defined for a wing on its own side, off the stroke-plane pole
    theta, phi, psi = wing_angles(q, side)
    assert same_rotation(wing_quaternion(theta, phi, psi, side), q, atol=1e-7)


def test_stroke_plane_geometry_of_design_md():
    b = deg(62.0)
    x_s, y_s, z_s = stroke_plane_axes(b)
    assert np.allclose(x_s, [np.cos(b), 0, np.sin(b)])
    assert np.allclose(z_s, [-np.sin(b), 0, np.cos(b)])
    # a right wing straight out to the side: stroke 0, deviation 0
    q = wing_quaternion(0.0, 0.0, 0.0, "right_wing")
    u, _ = wing_vectors(q, "right_wing")
    assert np.allclose(u, [0, 1, 0])
    # a wing swept forward along x_s: positive stroke position for both wings
    for side in ("left_wing", "right_wing"):
        q = wing_quaternion(deg(60), 0.0, 0.0, side)
        assert wing_angles(q, side)[0] == pytest.approx(deg(60))
    # dorsal deviation: the tip moves towards -z_s (up and forward in body coordinates)
    u, _ = wing_vectors(wing_quaternion(0.0, deg(20), 0.0, "left_wing"), "left_wing")
    assert u @ z_s == pytest.approx(-np.sin(deg(20)))
    assert u[2] < 0  # body z is down: dorsal is negative z


def test_angle_of_attack_follows_the_rotation_and_the_stroke_direction():
    n = 200
    ph = np.linspace(0, 4 * np.pi, n)
    theta = -deg(70) * np.cos(ph)  # downstroke (theta rising) when sin(ph) > 0
    psi = np.where(np.sin(ph) > 0, deg(40), deg(140))
    for side in ("left_wing", "right_wing"):
        alpha = np.rad2deg(angle_of_attack(wing_quaternion(theta, 0.0, psi, side), side))
        mid = np.abs(np.cos(ph)) < 0.5  # mid-stroke, away from the reversals
        assert np.allclose(alpha[mid], 40.0, atol=0.5)


def test_angle_of_attack_is_nan_for_a_still_wing_and_missing_frames():
    q = np.tile(wing_quaternion(0.2, 0.1, 1.0, "right_wing"), (10, 1))
    assert np.all(np.isnan(angle_of_attack(q, "right_wing")))
    q = wing_quaternion(np.linspace(0, 1, 10), 0.0, 0.5, "right_wing")
    q[4] = np.nan
    a = angle_of_attack(q, "right_wing")
    assert np.isnan(a[4]) and np.isfinite(a[0])


@given(st.floats(-179, 179), st.floats(-85, 85), st.floats(-179, 179))
def test_body_angles_round_trip(yaw, pitch, roll):
    q = body_quaternion(deg(yaw), deg(pitch), deg(roll))
    back = np.rad2deg(body_angles(q))
    assert np.allclose(back, [yaw, pitch, roll], atol=1e-6)


def test_positive_pitch_is_nose_up_and_yaw_is_heading():
    q = body_quaternion(deg(90), deg(30), 0.0)
    from flytrack.model import rotation_matrices

    x_body = rotation_matrices(q)[:, 0]
    assert x_body[2] == pytest.approx(np.sin(deg(30)))  # nose up in world z (up)
    assert x_body[0] == pytest.approx(0.0, abs=1e-12)
    # the level frame's z is gravity
    assert np.allclose(level_frame()[:, 2], [0, 0, -1])
    assert np.allclose(level_frame((0, 1.0, 0))[:, 2], [0, -1, 0])


def test_pose_kinematics_columns_and_units():
    n = 50
    qb = body_quaternion(deg(10.0), deg(40.0), deg(-5.0))
    qw = wing_quaternion(np.linspace(-1, 1, n), deg(5), deg(40), "left_wing")
    qr = wing_quaternion(np.linspace(-1, 1, n), deg(-5), deg(40), "right_wing")
    poses = make_state(np.zeros((n, 3)), np.tile(qb, (n, 1)), qw, qr)
    kin = pose_kinematics(poses, 6000.0, first_frame=10)
    assert kin["frame"][0] == 10 and kin["time_s"][1] == pytest.approx(11 / 6000.0)
    assert np.allclose(kin["body_pitch_deg"], 40.0) and np.allclose(kin["body_roll_deg"], -5.0)
    assert np.allclose(kin["left_deviation_deg"], 5.0)
    assert np.allclose(kin["right_deviation_deg"], -5.0)
    assert np.allclose(kin["left_stroke_deg"][[0, -1]], np.rad2deg([-1, 1]))
    assert np.allclose(kin["left_aoa_deg"], 40.0, atol=1e-6)
