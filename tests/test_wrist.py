"""jaxgrasp.wrist: rotation vectors against SciPy (float64), the object seen from a moved hand,
and the seeds around the object."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxgrasp
from jaxgrasp import wrist


@pytest.mark.parametrize("seed", range(4))
def test_rotation_vectors_match_scipy(seed):
    rng = np.random.default_rng(seed)
    for r in [np.zeros(3), 1e-7 * rng.normal(size=3), *rng.uniform(-np.pi, np.pi, (8, 3))]:
        want = Rotation.from_rotvec(r).as_matrix()
        got = np.asarray(wrist.rotvec_matrix(jnp.asarray(r, jnp.float32)), np.float64)
        np.testing.assert_allclose(got, want, atol=2e-6)
        back = wrist.matrix_rotvec(want)
        np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), want, atol=1e-9)
        assert np.linalg.norm(back) <= np.pi + 1e-9
    half = Rotation.from_rotvec([0.0, np.pi, 0.0]).as_matrix()
    np.testing.assert_allclose(Rotation.from_rotvec(wrist.matrix_rotvec(half)).as_matrix(), half,
                               atol=1e-9)


def test_rotation_vector_is_jit_and_vmap_consistent_and_smooth_at_zero():
    r = jnp.asarray(np.random.default_rng(0).uniform(-3, 3, (16, 3)), jnp.float32)
    np.testing.assert_allclose(jax.jit(jax.vmap(wrist.rotvec_matrix))(r),
                               np.stack([wrist.rotvec_matrix(x) for x in r]), atol=1e-6)
    g = jax.jacfwd(lambda x: wrist.rotvec_matrix(x).ravel())(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))


def test_object_in_hand_is_the_inverse_pose():
    box = jaxgrasp.Box((1.0, 2.0, 3.0), (0.5, -0.2, 3.0),
                       Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix())
    w = np.array([0.3, -0.4, 1.0, 0.5, -0.7, 0.2])
    seen = wrist.object_in_hand(box, jnp.asarray(w, jnp.float32))
    rot = Rotation.from_rotvec(w[3:]).as_matrix()
    # a point of the object, in the given frame, is R x + t in the hand frame's terms
    local = np.array([0.4, -0.9, 1.2])
    given = np.asarray(box.rotation) @ local + np.asarray(box.position)
    in_hand = rot.T @ (given - w[:3])
    np.testing.assert_allclose(np.asarray(seen.rotation) @ local + np.asarray(seen.position),
                               in_hand, atol=1e-5)


def test_seeds_face_the_object_from_outside():
    hand = jaxgrasp.salisbury_hand()
    box = jaxgrasp.Box((2.0, 2.0, 2.0), (0.0, 0.0, 0.0))
    seeds = wrist.seed_wrists(hand, box.geometry(), 64, seed=1, cone_deg=20.0)
    axis, reach = wrist.approach_axis(hand)
    bounds = wrist.wrist_bounds(hand, box.geometry())
    assert np.all(seeds >= bounds.lower) and np.all(seeds <= bounds.upper)
    for s in seeds:
        rot = Rotation.from_rotvec(s[3:]).as_matrix()
        centre = rot @ reach + s[:3]    # the reach centre: a fingertip radius inside a face
        sdf = float(box.signed_distance(jnp.asarray(centre, jnp.float32)))
        assert -0.375 - 1e-4 <= sdf <= 1e-4
        approach = rot @ axis                          # points into the object
        base = rot @ np.asarray(hand.base_positions, float).mean(axis=0) + s[:3]
        assert float(np.dot(approach, -base)) > 0     # from the palm towards the box centre
