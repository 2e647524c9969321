"""Balanced contact forces and the servo targets that apply them (jaxgrasp.grip)."""

from __future__ import annotations

import numpy as np
import pytest

from jaxgrasp.grip import balanced_forces, servo_step


def _check_balanced(points, normals, center, forces, friction, total):
    r = points - center
    scale = np.max(np.linalg.norm(r, axis=1))
    np.testing.assert_allclose(forces.sum(0), 0.0, atol=1e-7 * total)
    np.testing.assert_allclose(np.cross(r, forces).sum(0), 0.0, atol=1e-7 * total * scale)
    normal = np.einsum("id,id->i", forces, normals)
    tangential = np.linalg.norm(forces - normal[:, None] * normals, axis=1)
    assert normal.sum() == pytest.approx(total, rel=1e-7)
    assert np.all(normal > 0)
    # the pyramid's edges lie on the cone, so its forces lie inside the cone
    assert np.all(tangential <= friction * normal * (1 + 1e-9) + 1e-12)
    return normal, tangential


@pytest.mark.parametrize("n", [3, 4, 5])
@pytest.mark.parametrize("seed", range(4))
def test_contacts_around_a_sphere_balance_inside_the_cones(n, seed):
    """Contacts spread around a sphere, normals to its centre: the forces found balance, push
    every contact, sum to the asked normal force and keep within the friction pyramids."""
    rng = np.random.default_rng(seed)
    center = rng.normal(size=3)
    angles = 2 * np.pi * (np.arange(n) + 0.3 * rng.random(n)) / n
    tilt = 0.4 * rng.standard_normal(n)
    d = np.stack([np.cos(angles) * np.cos(tilt), np.sin(angles) * np.cos(tilt), np.sin(tilt)], 1)
    points = center + 0.03 * d
    normals = -d
    forces = balanced_forces(points, normals, center, 0.5, 7.0)
    assert forces is not None
    _check_balanced(points, normals, center, forces, 0.5, 7.0)


def test_an_antipodal_pair_and_a_symmetric_tripod_need_no_friction():
    center = np.zeros(3)
    points = np.array([[-1.0, 0, 0], [1.0, 0, 0]])
    forces = balanced_forces(points, -points, center, 0.5, 4.0)
    np.testing.assert_allclose(forces, [[2.0, 0, 0], [-2.0, 0, 0]], atol=1e-9)
    a = 2 * np.pi * np.arange(3) / 3
    points = np.stack([np.cos(a), np.sin(a), np.zeros(3)], 1)
    forces = balanced_forces(points, -points, center, 0.5, 3.0)
    np.testing.assert_allclose(forces, -points, atol=1e-9)  # 1 N each, purely normal


@pytest.mark.parametrize("offset, feasible", [(0.2, True), (0.45, True), (0.6, False),
                                              (1.0, False)])
def test_an_offset_pinch_balances_only_inside_the_friction_cone(offset, feasible):
    """Two fingertips on opposite faces, offset by ``offset`` along the face over a width of
    2: two forces balance only along the line joining the contacts, which leaves the
    friction cones (coefficient 0.25) beyond an offset of 2 * 0.25 = 0.5."""
    points = np.array([[-1.0, -offset / 2, 0.0], [1.0, offset / 2, 0.0]])
    normals = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    forces = balanced_forces(points, normals, np.zeros(3), 0.25, 2.0)
    if not feasible:
        assert forces is None
        return
    _check_balanced(points, normals, np.zeros(3), forces, 0.25, 2.0)
    line = (points[1] - points[0]) / np.linalg.norm(points[1] - points[0])
    np.testing.assert_allclose(forces[0] / np.linalg.norm(forces[0]), line, atol=1e-7)


def test_no_balance_from_one_contact_or_one_side():
    n = np.array([[0.0, 0, -1]])
    assert balanced_forces(np.array([[0.0, 0, 1]]), n, np.zeros(3), 0.5, 1.0) is None
    points = np.array([[0.0, 0, 1], [0.5, 0, 1], [-0.5, 0.3, 1]])  # all on the top face
    assert balanced_forces(points, np.repeat(n, 3, 0), np.zeros(3), 0.5, 1.0) is None


def test_servo_step_applies_the_force():
    rng = np.random.default_rng(1)
    jac = rng.normal(size=(3, 4)) * 0.05
    a = rng.normal(size=(4, 4))
    stiffness = a @ a.T + 0.5 * np.eye(4)
    force = rng.normal(size=3)
    step = servo_step(jac, stiffness, force)
    np.testing.assert_allclose(stiffness @ step, jac.T @ force, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(servo_step(jac, 2.0 * np.eye(4), force), jac.T @ force / 2.0)
    # a coordinate without a servo (zero stiffness) is left where it is
    stiffness[3, :] = stiffness[:, 3] = 0.0
    step = servo_step(jac, stiffness, force)
    np.testing.assert_allclose((stiffness @ step)[:3], (jac.T @ force)[:3], atol=1e-10)
    assert step[3] == pytest.approx(0.0, abs=1e-12)
