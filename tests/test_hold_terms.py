"""Tests for the hold-test terms: metrics.face_margins / face_margin and the squeeze model
(metrics.squeeze_response / squeeze_rotation): hand-worked cases, jit == plain, no NaN."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import fitness as fit
from jaxgrasp import metrics as M
from jaxgrasp.hands import get_hand
from jaxgrasp.objectives import OBJECTIVES, objective_weights
from jaxgrasp.objects import Box

HAND = get_hand("salisbury")


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


POSES = [(np.zeros(3), np.eye(3)),
         (np.array([0.3, -0.2, 2.5]), _rot([1, 2, 3], 0.7))]


# ----------------------------------------------------------------------------- face margin
@pytest.mark.parametrize("position, rotation", POSES)
@pytest.mark.parametrize("local, margin", [
    ((0.9, 0.2, 0.1), 0.3),     # on face +x: min(0.5 - 0.2, 0.5 - 0.1)
    ((0.1, -0.8, -0.35), 0.15),  # on face -y: min(0.5 - 0.1, 0.5 - 0.35)
    ((0.0, 0.0, 0.7), 0.5),     # face centre
    ((0.9, 0.9, 0.0), 0.0),     # beyond an edge
    ((0.8, 0.9, 1.0), 0.0),     # beyond a corner
    ((0.45, 0.1, 0.0), 0.4),    # inside, nearest face +x: min(0.5 - 0.1, 0.5)
])
def test_face_margins_hand_worked(position, rotation, local, margin):
    h = np.array([0.5, 0.5, 0.5])
    tip = position + rotation @ np.asarray(local)
    got = M.face_margins(position, rotation, h, tip[None])
    np.testing.assert_allclose(got, [margin], atol=1e-5)


def test_face_margin_term_counts_touching_fingertips_only():
    box = Box((1.0, 1.0, 1.0))
    r = float(HAND.fingertip_radius)
    tips = jnp.array([[0.5 + r - 0.01, 0.2, 0.1],    # touching face +x, margin 0.3 -> cap 0.2
                      [-0.1, 0.5 + r - 0.01, 0.45],   # touching face +y, margin 0.05
                      [0.0, 0.0, -0.5 - r - 0.1]])    # 0.1 in short of face -z
    ctx = fit.make_context(HAND, jnp.zeros((3, 3)), box)._replace(
        kin=fit.make_context(HAND, jnp.zeros((3, 3)), box).kin._replace(fingertips=tips))
    np.testing.assert_allclose(fit.face_margin(ctx), M.FACE_MARGIN_CAP + 0.05, atol=1e-5)


# ----------------------------------------------------------------------------- squeeze model
def _pinch(s, depth=0.2, rotation=None, center=None):
    """Two fingertips with identity Jacobians pressing faces -x and +x of a unit cube at
    points offset by +-s along z (a third, inactive finger)."""
    rotation = np.eye(3) if rotation is None else rotation
    center = np.zeros(3) if center is None else center
    pts = np.array([[-0.5, 0.0, s], [0.5, 0.0, -s], [0.0, 0.5, 0.0]])
    nrm = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, -1.0, 0]])
    pts = pts @ rotation.T + center
    nrm = nrm @ rotation.T
    jac = np.broadcast_to(np.eye(3), (3, 3, 3))
    return (jnp.asarray(pts, jnp.float32), jnp.asarray(nrm, jnp.float32),
            jnp.full((3,), depth, jnp.float32), jnp.asarray(jac, jnp.float32),
            jnp.asarray(center, jnp.float32), jnp.array([True, True, False]))


@pytest.mark.parametrize("position, rotation", POSES)
@pytest.mark.parametrize("s", [0.0, 0.1, 0.3])
def test_squeeze_offset_pinch_hand_worked(position, rotation, s):
    # equal isotropic stiffness k: no net force, so no translation; the couple 2 d s of the
    # offset pushes turns the cube until the tangential deflections balance it:
    # w * sum |r_i|^2 = 2 d s  ->  w = d s / (0.25 + s^2)  (independent of k; the rotation
    # is about y, so the torsion about the normals x does not enter)
    d = 0.2
    rot, trans, forces, active = M.squeeze_response(*_pinch(s, d, rotation, position))
    np.testing.assert_allclose(rot, d * s / (0.25 + s * s), rtol=1e-3, atol=2e-5)
    np.testing.assert_allclose(trans, 0.0, atol=1e-5)
    np.testing.assert_allclose(forces[0], -forces[1], atol=1e-4)
    np.testing.assert_allclose(forces[2], 0.0, atol=0)
    assert active.tolist() == [True, True, False]


def test_squeeze_third_finger_mask_equals_removal_and_is_jittable():
    args = _pinch(0.2)
    full = M.squeeze_response(*args)
    pts, nrm, dep, jac, c, act = args
    two = M.squeeze_response(pts[:2], nrm[:2], dep[:2], jac[:2], c, act[:2])
    np.testing.assert_allclose(full[0], two[0], rtol=1e-5)
    jitted = jax.jit(M.squeeze_response)(*args)
    for a, b in zip(full, jitted):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_squeeze_unopposed_finger_translates_and_no_contact_is_zero():
    pts, nrm, dep, jac, c, _ = _pinch(0.0)
    # all three push: the unopposed +y finger shoves the cube along -y by d/3 (the two pinch
    # fingers resist with their tangential stiffness)
    rot, trans, forces, active = M.squeeze_response(pts, nrm, dep, jac, c)
    np.testing.assert_allclose(trans, 0.2 / 3, rtol=1e-3)
    assert bool(jnp.all(active))
    out = M.squeeze_response(pts, nrm, dep, jac, c, jnp.zeros(3, bool))
    assert float(out[0]) == 0.0 and float(out[1]) == 0.0
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in out[:3])


def test_squeeze_constants_match_the_hold_test():
    from jaxgrasp.physics import INCH, ValidationConfig

    assert M.SQUEEZE_DEPTH_IN == ValidationConfig().squeeze_depth
    np.testing.assert_allclose(M.SQUEEZE_DAMPING_IN * INCH, 1e-3)  # physics.squeeze_targets


def test_fingertip_jacobians_match_finite_differences():
    from jaxgrasp.kinematics import forward_kinematics

    q = jnp.array([[0.2, 0.6, 0.9], [-0.3, 0.4, 1.1], [0.1, 0.7, 0.5]])
    kin = forward_kinematics(HAND, q)
    axes = jnp.einsum("fjab,fjb->fja", kin.link_rotations, jnp.asarray(HAND.joint_axes))
    jac = M.fingertip_jacobians(kin.fingertips, kin.joint_positions, axes)
    full = jax.jacfwd(lambda q: forward_kinematics(HAND, q).fingertips)(q)  # [F,3,F,J]
    ref = jnp.stack([full[f, :, f, :] for f in range(3)])
    np.testing.assert_allclose(jac, ref, atol=1e-4)


def test_hold_objective_and_terms_on_real_grasps():
    assert "hold" in OBJECTIVES
    hold = dict(OBJECTIVES["hold"])
    assert objective_weights("hold") == hold
    assert set(hold) <= set(fit.TERMS)
    box = Box((1.0, 1.0, 6.0), (0.0, 0.0, 3.75))
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(HAND.lower), np.asarray(HAND.upper)
    q = jnp.asarray(rng.uniform(lo, hi, (64, 3, 3)), jnp.float32)

    def terms(q):
        ctx = fit.make_context(HAND, q, box)
        return fit.squeeze_rotation(ctx), fit.face_margin(ctx)

    rot, margin = jax.jit(jax.vmap(terms))(q)
    assert np.all(np.isfinite(rot)) and np.all(np.isfinite(margin))
    assert np.all((rot >= 0) & (rot <= M.SQUEEZE_MAX_ROTATION))
    assert np.all((margin >= 0) & (margin <= 3 * M.FACE_MARGIN_CAP + 1e-6))
    plain = terms(q[0])
    np.testing.assert_allclose(plain[0], rot[0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(plain[1], margin[0], rtol=1e-5, atol=1e-6)


def test_solve_spd_matches_numpy():
    rng = np.random.default_rng(0)
    for n in (3, 6):
        a = rng.normal(size=(n, n))
        a = a @ a.T + 0.1 * np.eye(n)
        b = rng.normal(size=n)
        got = M._solve_spd(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
        np.testing.assert_allclose(got, np.linalg.solve(a, b), rtol=2e-3, atol=2e-3)
