"""Tests for jaxgrasp.metrics: hand-worked grasps, exact convex-hull references, jit/vmap."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import nnls
from scipy.spatial import ConvexHull, QhullError

from jaxgrasp import metrics as M

# Measured bound (docs/metrics.md): support-function Q1 minus the exact hull Q1, same 8-edge cone,
# default settings (512 directions, 16 starts x 32 steps).  Measured max: 0.020.
Q1_ERROR_BOUND = 0.03
FLOAT_TOL = 1e-4  # float32 slack on the upper-bound side

POINT = M.ContactModel(soft_finger=False)
FRICTIONLESS = M.ContactModel(friction=0.0, soft_finger=False)
ORIGIN = jnp.zeros(3)


# ----------------------------------------------------------------------------- exact reference
def _min_norm_point(W):
    """Min-norm point of conv(rows of W): NNLS with a heavily weighted sum-to-one row."""
    rho = 1e4
    A = np.vstack([W.T, rho * np.ones((1, len(W)))])
    b = np.concatenate([np.zeros(W.shape[1]), [rho]])
    lam, _ = nnls(A, b, maxiter=10000)
    return W.T @ (lam / lam.sum())


def exact_q1(W):
    """Signed Q1 of conv(W), W [N, 6] (float64): the inscribed radius (min facet offset of the
    qhull hull) if the origin is strictly inside, else -dist(0, hull) from the min-norm point,
    checked by its duality certificate (h(-x/|x|) = -|x|)."""
    W = np.asarray(W, np.float64)
    try:
        off = ConvexHull(W).equations[:, -1]
        if np.max(off) < 0:
            return float(-np.max(off))
    except QhullError:  # lower-dimensional: the origin cannot be interior
        pass
    x = _min_norm_point(W)
    d = np.linalg.norm(x)
    if d < 1e-9:
        return 0.0
    gap = np.max(W @ (-x / d)) + d
    assert 0 <= gap + 1e-9 and gap < 1e-6, gap
    return float(-d)


def _random_grasps(seed, n, C):
    """Half on box faces (face normals inward), half random points and unit normals."""
    rng = np.random.default_rng(seed)
    P, N = [], []
    for i in range(n):
        if i < n // 2:
            he = rng.uniform(0.5, 1.0, 3)
            faces = rng.integers(3, size=C)
            sgn = rng.choice([-1.0, 1.0], size=C)
            p = rng.uniform(-he, he, size=(C, 3))
            nrm = np.zeros((C, 3))
            p[np.arange(C), faces] = sgn * he[faces]
            nrm[np.arange(C), faces] = -sgn
        else:
            p = rng.normal(size=(C, 3))
            p /= np.maximum(1.0, np.linalg.norm(p, axis=1, keepdims=True) / 1.5)
            nrm = rng.normal(size=(C, 3))
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        P.append(p)
        N.append(nrm)
    return np.asarray(P, np.float32), np.asarray(N, np.float32)


REF_MODEL = M.ContactModel(friction=0.6, torsional=0.2, num_cone_edges=8, torque_scale=1.5)


def _batched_q1(model, polyhedral):
    f = lambda p, n: M.epsilon_quality(p, n, ORIGIN, model, polyhedral=polyhedral)
    return jax.jit(jax.vmap(f))


@pytest.mark.parametrize("C", [3, 4])
def test_q1_matches_exact_hull_same_polyhedral_cone(C):
    P, N = _random_grasps(C, 40, C)
    q = np.asarray(_batched_q1(REF_MODEL, True)(P, N))
    ex = np.array([exact_q1(M.primitive_wrenches(p, n, ORIGIN, REF_MODEL)) for p, n in zip(P, N)])
    assert (ex > 0).sum() >= 5 and (ex < 0).sum() >= 5  # both regimes are exercised
    err = q - ex
    assert err.min() >= -FLOAT_TOL, err.min()  # support-function min is an upper bound
    assert err.max() <= Q1_ERROR_BOUND, err.max()
    assert np.all((q > 0) >= (ex > 0))  # an FC grasp is never reported as non-FC


def test_q1_circular_cone_sandwiched_by_polyhedral_hulls():
    """Inscribed (mu) and circumscribed (mu / cos(pi/m)) 8-edge cones bound the circular cone."""
    P, N = _random_grasps(7, 30, 3)
    outer = REF_MODEL._replace(friction=REF_MODEL.friction / np.cos(np.pi / 8))
    q_circ = np.asarray(_batched_q1(REF_MODEL, False)(P, N))
    q_poly = np.asarray(_batched_q1(REF_MODEL, True)(P, N))
    lo = np.array([exact_q1(M.primitive_wrenches(p, n, ORIGIN, REF_MODEL)) for p, n in zip(P, N)])
    hi = np.array([exact_q1(M.primitive_wrenches(p, n, ORIGIN, outer)) for p, n in zip(P, N)])
    assert np.all(q_circ >= lo - FLOAT_TOL)
    assert np.all(q_circ <= hi + Q1_ERROR_BOUND)
    # The circular cone contains the inscribed polygon: its Q1 is (up to the error) larger.
    assert np.all(q_circ >= q_poly - Q1_ERROR_BOUND)


# ----------------------------------------------------------------------------- hand-worked cases
def _antipodal(a=1.0):
    return jnp.array([[a, 0.0, 0.0], [-a, 0.0, 0.0]]), jnp.array([[-1.0, 0, 0], [1.0, 0, 0]])


def test_two_antipodal_frictionless_not_force_closure():
    p, n = _antipodal()
    q = M.epsilon_quality(p, n, ORIGIN, FRICTIONLESS)
    assert abs(float(q)) < 1e-5  # the segment through the origin: distance 0
    assert not bool(M.force_closure(p, n, ORIGIN, FRICTIONLESS))


def test_antipodal_point_contacts_with_friction_not_force_closure():
    p, n = _antipodal()
    q = M.epsilon_quality(p, n, ORIGIN, POINT)
    assert abs(float(q)) < 1e-5  # no torque about the contact line: W is flat through 0
    assert float(M.min_singular_value(M.grasp_matrix(p, n, ORIGIN, POINT))) < 1e-5
    assert not bool(M.force_closure(p, n, ORIGIN, POINT))


def test_antipodal_soft_fingers_force_closure_with_exact_q1():
    """Hand-worked: with a = L = 1, mu = 0.6, Q1 = gamma / L whenever gamma / L <= 1 / K,
    K = sqrt(1 + mu^-2 + (mu a / L)^-2) = 2.56 (docs/metrics.md); gamma = 0.1 gives 0.1."""
    p, n = _antipodal()
    model = M.ContactModel(friction=0.6, torsional=0.1, torque_scale=1.0, soft_finger=True)
    q = float(M.epsilon_quality(p, n, ORIGIN, model))
    assert 0.1 - FLOAT_TOL <= q <= 0.1 + 2e-3
    assert bool(M.force_closure(p, n, ORIGIN, model))
    ex = exact_q1(M.primitive_wrenches(p, n, ORIGIN, model))
    assert ex == pytest.approx(0.1, abs=1e-6)  # polyhedral cone: same value (torsion-limited)


@pytest.mark.parametrize("model", [POINT, M.DEFAULT_MODEL], ids=["point", "soft"])
def test_single_contact_not_force_closure(model):
    p, n = jnp.array([[1.0, 0.0, 0.0]]), jnp.array([[-1.0, 0.0, 0.0]])
    q = float(M.epsilon_quality(p, n, ORIGIN, model))
    assert q == pytest.approx(-1.0, abs=1e-5)  # nearest wrench: the pure normal force, |w| = 1
    assert not bool(M.force_closure(p, n, ORIGIN, model))


def test_three_symmetric_contacts_force_closure():
    """Three contacts 120 deg apart around z, inward radial normals, mu = 0.6 point contacts."""
    th = 2 * np.pi * np.arange(3) / 3 + 0.3
    p = np.stack([np.cos(th), np.sin(th), np.zeros(3)], axis=1).astype(np.float32)
    n = -p
    q = float(M.epsilon_quality(p, n, ORIGIN, POINT, polyhedral=True))
    ex = exact_q1(M.primitive_wrenches(p, n, ORIGIN, POINT))
    assert ex > 0.05
    assert ex - FLOAT_TOL <= q <= ex + Q1_ERROR_BOUND
    assert bool(M.force_closure(p, n, ORIGIN, POINT))
    assert not bool(M.force_closure(p, n, ORIGIN, FRICTIONLESS))  # 3 frictionless: never FC


def test_box_thumb_and_two_fingers():
    """A 2 x 2 x 2 box: thumb on the +x face centre, fingers on the -x face at y = +-0.6."""
    p = jnp.array([[1.0, 0.0, 0.0], [-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]])
    n = jnp.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    L = M.box_torque_scale(jnp.ones(3))
    for model in (POINT, M.DEFAULT_MODEL):
        model = model._replace(torque_scale=float(L))
        assert bool(M.force_closure(p, n, ORIGIN, model))
        ex = exact_q1(M.primitive_wrenches(p, n, ORIGIN, model))
        q = float(M.epsilon_quality(p, n, ORIGIN, model, polyhedral=True))
        assert ex > 0 and ex - FLOAT_TOL <= q <= ex + Q1_ERROR_BOUND
    assert float(M.epsilon_quality(p, n, ORIGIN, FRICTIONLESS)) <= 1e-6


def test_three_face_centres_not_force_closure():
    """Contacts pushing along -x, -y, -z cannot resist a push along (1, 1, 1) with mu = 0.6."""
    p = jnp.eye(3)
    n = -jnp.eye(3)
    assert float(M.epsilon_quality(p, n, ORIGIN, POINT)) < 0
    assert not bool(M.force_closure(p, n, ORIGIN, POINT))


# ----------------------------------------------------------------------------- masks and terms
def test_mask_excludes_contacts_and_empty_value():
    th = 2 * np.pi * np.arange(3) / 3
    p = np.stack([np.cos(th), np.sin(th), np.zeros(3)], axis=1).astype(np.float32)
    extra_p = np.concatenate([p, [[5.0, 5.0, 5.0]]]).astype(np.float32)
    extra_n = np.concatenate([-p, [[0.0, 0.0, 1.0]]]).astype(np.float32)
    active = jnp.array([True, True, True, False])
    q3 = M.epsilon_quality(p, -p, ORIGIN, POINT)
    q4 = M.epsilon_term(extra_p, extra_n, active, ORIGIN, POINT)
    # Same set, but float32 round-off can steer the local refinement differently.
    assert float(q4) == pytest.approx(float(q3), abs=5e-3)
    s3 = M.grasp_isotropy_term(p, -p, jnp.ones(3, bool), ORIGIN, POINT)
    s4 = M.grasp_isotropy_term(extra_p, extra_n, active, ORIGIN, POINT)
    assert float(s4) == pytest.approx(float(s3), abs=1e-5)
    none = jnp.zeros(4, bool)
    assert float(M.epsilon_term(extra_p, extra_n, none, ORIGIN)) == M.EMPTY_Q1
    assert float(M.grasp_isotropy_term(extra_p, extra_n, none, ORIGIN)) == 0.0


# ----------------------------------------------------------------------------- frames, G, sigma
def test_contact_frames_orthonormal_no_nan():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(200, 3))
    special = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                        [0, 1e-8, -1], [1e-8, 0, 1]], float)
    n = np.concatenate([n, special])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    F = np.asarray(M.contact_frames(jnp.asarray(n, jnp.float32)))
    assert np.all(np.isfinite(F))
    eye = np.broadcast_to(np.eye(3), F.shape)
    np.testing.assert_allclose(np.swapaxes(F, -1, -2) @ F, eye, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-5)
    np.testing.assert_allclose(F[..., 2], n, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(M.contact_frames(jnp.zeros((1, 3))))))


@pytest.mark.parametrize("model", [POINT, M.DEFAULT_MODEL], ids=["point", "soft"])
def test_grasp_matrix_maps_forces_to_wrenches(model):
    P, N = _random_grasps(3, 2, 3)
    p, n, c = P[1], N[1], np.array([0.1, -0.2, 0.3], np.float32)
    model = model._replace(torque_scale=2.0)
    G = np.asarray(M.grasp_matrix(p, n, c, model))
    k = model.columns_per_contact
    assert G.shape == (6, 3 * k)
    F = np.asarray(M.contact_frames(n))
    rng = np.random.default_rng(1)
    x = rng.normal(size=3 * k)
    w = np.zeros(6)
    for i in range(3):
        f = F[i] @ x[i * k:i * k + 3]
        w[:3] += f
        w[3:] += np.cross(p[i] - c, f) / 2.0
        if k == 4:
            w[3:] += x[i * k + 3] * n[i] / 2.0
    np.testing.assert_allclose(G @ x, w, atol=1e-5)
    s = float(M.min_singular_value(G))
    assert s == pytest.approx(np.linalg.svd(G, compute_uv=False)[-1], rel=1e-3, abs=1e-5)
    # Primitive wrenches are G-images of cone edges (rows grouped by contact).
    W = np.asarray(M.primitive_wrenches(p, n, c, model))
    assert W.shape == (3 * model.num_cone_edges * (2 if model.soft_finger else 1), 6)
    th = 2 * np.pi / model.num_cone_edges
    f0 = np.array([model.friction, 0.0, 1.0] + ([model.torsional] if k == 4 else []))
    np.testing.assert_allclose(W[0], G[:, :k] @ f0, atol=1e-5)
    f1 = np.array([model.friction * np.cos(th), model.friction * np.sin(th), 1.0]
                  + ([model.torsional] if k == 4 else []))
    np.testing.assert_allclose(W[1], G[:, :k] @ f1, atol=1e-5)


def test_support_function_upper_bounds_and_q1_identity():
    """min_u h(u) on the sphere never undershoots the exact signed Q1 (any direction set)."""
    P, N = _random_grasps(11, 10, 3)
    dirs = M.wrench_directions(2048, key=jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(dirs), axis=1), 1.0, atol=1e-5)
    for p, n in zip(P, N):
        ex = exact_q1(M.primitive_wrenches(p, n, ORIGIN, REF_MODEL))
        h = np.asarray(M.support_function(p, n, ORIGIN, dirs, REF_MODEL, polyhedral=True))
        W = np.asarray(M.primitive_wrenches(p, n, ORIGIN, REF_MODEL))
        np.testing.assert_allclose(h, np.max(np.asarray(dirs) @ W.T, axis=1), atol=1e-5)
        assert h.min() >= ex - FLOAT_TOL


def test_wrench_directions_deterministic_and_spread():
    d1, d2 = np.asarray(M.wrench_directions(256)), np.asarray(M.wrench_directions(256))
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_allclose(np.linalg.norm(d1, axis=1), 1.0, atol=1e-5)
    cos = d1 @ d1.T - 2 * np.eye(256)
    assert cos.max() < 0.95  # no near-duplicates


# ----------------------------------------------------------------------------- box contacts
def test_contacts_from_box_faces_edges_corners_inside():
    he = jnp.array([1.0, 0.5, 0.25])
    tips = jnp.array([
        [1.3, 0.1, 0.0],    # outside +x face, touching (0.3 - 0.375 < 0)
        [1.5, 0.8, 0.0],    # outside near the +x+y edge: blended normal
        [1.2, 0.7, 0.45],   # near the corner, 0.346 away: touching
        [0.0, 0.0, 0.2],    # inside, nearest face +z
        [0.0, 3.0, 0.0],    # far away: inactive
    ])
    pts, nrm, act = M.contacts_from_box(jnp.zeros(3), jnp.eye(3), he, tips, 0.375, 0.05)
    pts, nrm, act = map(np.asarray, (pts, nrm, act))
    np.testing.assert_allclose(pts[0], [1.0, 0.1, 0.0], atol=1e-6)
    np.testing.assert_allclose(nrm[0], [-1.0, 0.0, 0.0], atol=1e-6)
    d = np.array([0.5, 0.3, 0.0])
    np.testing.assert_allclose(nrm[1], -d / np.linalg.norm(d), atol=1e-6)
    np.testing.assert_allclose(pts[2], [1.0, 0.5, 0.25], atol=1e-6)
    np.testing.assert_allclose(pts[3], [0.0, 0.0, 0.25], atol=1e-6)
    np.testing.assert_allclose(nrm[3], [0.0, 0.0, -1.0], atol=1e-6)
    np.testing.assert_array_equal(act, [True, False, True, True, False])
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)


def test_contacts_from_box_rotated_and_on_surface():
    ang = 0.7
    R = jnp.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1.0]])
    c = jnp.array([0.5, -1.0, 2.0])
    he = jnp.array([1.0, 0.5, 0.25])
    local = jnp.array([[1.2, 0.0, 0.0], [1.0, 0.2, 0.0], [0.3, -0.5, 0.1]])  # last two on it
    tips = local @ R.T + c
    pts, nrm, act = M.contacts_from_box(c, R, he, tips, 0.375, 0.05)
    assert np.all(np.isfinite(np.asarray(nrm)))
    np.testing.assert_allclose(np.asarray(nrm[0]), -np.asarray(R[:, 0]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(nrm[1]), -np.asarray(R[:, 0]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(nrm[2]), np.asarray(R[:, 1]), atol=1e-5)
    expect = np.asarray(jnp.array([1.0, 0, 0]) @ R.T + c)
    np.testing.assert_allclose(np.asarray(pts[0]), expect, atol=1e-5)
    assert bool(jnp.all(act))


# ----------------------------------------------------------------------------- jit / vmap
def _fns():
    c = jnp.array([0.0, 0.1, 0.0])
    he = jnp.array([1.0, 0.7, 0.5])
    return {
        "epsilon": lambda p, n, a: M.epsilon_term(p, n, a, c),
        "epsilon_point": lambda p, n, a: M.epsilon_term(p, n, a, c, POINT),
        "isotropy": lambda p, n, a: M.grasp_isotropy_term(p, n, a, c),
        "force_closure": lambda p, n, a: M.force_closure(p, n, c, mask=a),
        "grasp_matrix": lambda p, n, a: M.grasp_matrix(p, n, c, active=a),
        "frames": lambda p, n, a: M.contact_frames(n),
        "primitive": lambda p, n, a: M.primitive_wrenches(p, n, c),
        "box": lambda p, n, a: M.contacts_from_box(c, jnp.eye(3), he, p, 0.375)[1],
    }


@pytest.mark.parametrize("name", list(_fns()))
def test_jit_and_vmap_match_plain(name):
    f = _fns()[name]
    P, N = _random_grasps(5, 6, 3)
    A = np.ones((6, 3), bool)
    A[0, 1] = False
    plain = np.stack([np.asarray(f(p, n, a)) for p, n, a in zip(P[:3], N[:3], A[:3])])
    vm = np.asarray(jax.jit(jax.vmap(f))(P, N, A))
    jt = np.asarray(jax.jit(f)(P[2], N[2], A[2]))
    # epsilon: batched float32 round-off can steer the local refinement slightly differently.
    atol = 2e-3 if name.startswith("epsilon") else 1e-5
    np.testing.assert_allclose(vm[:3], plain, rtol=1e-5, atol=atol)
    np.testing.assert_allclose(jt, plain[2], rtol=1e-5, atol=atol)


def test_epsilon_gradient_finite():
    P, N = _random_grasps(9, 2, 3)
    g = jax.grad(functools.partial(M.epsilon_quality, center=ORIGIN))(jnp.asarray(P[0]),
                                                                     jnp.asarray(N[0]))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("cols", [2, 3, 6, 12])
def test_smallest_eigenpair_against_float64_lapack(cols):
    """Jacobi (no LAPACK call) vs numpy's float64 eigh on G G^T, rank-deficient ones too:
    eigenvalue and residual within 1e-6 of |A|, under jit and vmap as in plain calls."""
    rng = np.random.default_rng(cols)
    G = rng.normal(size=(200, 6, cols)) * rng.uniform(0.01, 10.0, size=(200, 6, 1))
    A = G @ np.swapaxes(G, -1, -2)
    lam, vec = (np.asarray(x, np.float64) for x in
                jax.jit(jax.vmap(M.smallest_eigenpair))(jnp.asarray(A, jnp.float32)))
    ref = np.linalg.eigvalsh(A)[:, 0]
    scale = np.linalg.norm(A, axis=(-2, -1))
    assert np.max(np.abs(lam - ref) / scale) < 1e-6
    resid = np.linalg.norm(A @ vec[..., None] - ref[:, None, None] * vec[..., None],
                           axis=(-2, -1)) / scale
    assert resid.max() < 1e-6
    np.testing.assert_allclose(np.linalg.norm(vec, axis=-1), 1.0, atol=1e-5)
    plain = M.smallest_eigenpair(jnp.asarray(A[0], jnp.float32))
    np.testing.assert_allclose(plain[0], lam[0], rtol=1e-6, atol=1e-6 * scale[0])
