"""Euler angles of docs/conventions.md (paper Eq. 19 with the world frame as reference)."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from receiver.geometry.attitude import euler_from_rotation, rotation_from_euler, tilt_from_rotation, wrap_angle

angle = st.floats(-np.pi + 1e-6, np.pi - 1e-6)
half = st.floats(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3)


@settings(max_examples=200, deadline=None)
@given(angle, half, angle)
def test_euler_round_trip(pitch, roll, azimuth):
    R = rotation_from_euler(pitch, roll, azimuth)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(wrap_angle(euler_from_rotation(R) - [pitch, roll, azimuth]), 0.0, atol=1e-9)


def test_identity_is_camera_looking_straight_up():
    R = rotation_from_euler(0.0, 0.0, 0.0)
    assert np.allclose(R, np.eye(3))
    assert np.allclose(R @ [0, 0, 1], [0, 0, 1])        # optical axis = world +z
    assert tilt_from_rotation(R) == 0.0


def test_sign_conventions_of_the_optical_axis():
    a = 0.3
    # Positive pitch tilts the optical axis toward world +y, positive roll toward world -x.
    assert np.allclose(rotation_from_euler(a, 0, 0) @ [0, 0, 1], [0, np.sin(a), np.cos(a)])
    assert np.allclose(rotation_from_euler(0, a, 0) @ [0, 0, 1], [-np.sin(a), 0, np.cos(a)])
    # Azimuth: world +x seen at +azimuth from camera +x toward camera +y.
    assert np.allclose(rotation_from_euler(0, 0, a).T @ [1, 0, 0], [np.cos(a), np.sin(a), 0])
    assert np.isclose(tilt_from_rotation(rotation_from_euler(0.2, -0.1, 1.0)), np.arccos(np.cos(0.2) * np.cos(0.1)))


def test_eq19_product_order():
    # R_camera_from_world = Rz(azimuth) Ry(roll) Rx(pitch), built independently here.
    p, r, g = 0.4, -0.2, 2.0
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    ry = np.array([[np.cos(r), 0, np.sin(r)], [0, 1, 0], [-np.sin(r), 0, np.cos(r)]])
    rz = np.array([[np.cos(g), -np.sin(g), 0], [np.sin(g), np.cos(g), 0], [0, 0, 1]])
    assert np.allclose(rotation_from_euler(p, r, g).T, rz @ ry @ rx)
