"""Rotation vectors: the closed-form log map inverts rodrigues everywhere, half turns included."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stereo_fisheye.geometry.so3 import rodrigues, rotation_vector


def test_rotation_vector_matches_scipy_on_random_rotations():
    Rs = Rotation.random(5000, random_state=3).as_matrix()
    np.testing.assert_allclose(rotation_vector(Rs), Rotation.from_matrix(Rs).as_rotvec(), atol=1e-13)
    assert rotation_vector(Rs[0]).shape == (3,) and rotation_vector(Rs.reshape(50, 100, 3, 3)).shape == (50, 100, 3)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-3, 0.5, 2.0, 3.0, np.pi - 0.15, np.pi - 1e-3, np.pi - 1e-7,
                                   np.pi - 1e-10])
def test_rotation_vector_inverts_rodrigues(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    axis = rng.normal(size=(200, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    w = axis * angle
    back = rotation_vector(rodrigues(w))
    np.testing.assert_allclose(back, w, atol=1e-13)  # arccos alone would lose ~1e-8 near 0 and pi


def test_half_turn_axis_up_to_sign():
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    w = rotation_vector(rodrigues(np.pi * axis))
    assert np.linalg.norm(w) == pytest.approx(np.pi, abs=1e-12)
    assert abs(abs(w @ axis) - np.pi) < 1e-12
    np.testing.assert_allclose(rodrigues(w), rodrigues(np.pi * axis), atol=1e-14)


def test_rodrigues_matches_scipy_and_its_series():
    w = np.random.default_rng(4).normal(size=(4000, 3)) * 1.5
    np.testing.assert_allclose(rodrigues(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
    for t in (0.0, 1e-9, 9.9e-7, 1.01e-6, 1e-3):  # both sides of the small-angle series
        v = np.array([t, -t / 2, t / 3])
        np.testing.assert_allclose(rodrigues(v), Rotation.from_rotvec(v).as_matrix(), atol=2e-16)
    assert rodrigues(np.zeros((2, 4, 3))).shape == (2, 4, 3, 3)
