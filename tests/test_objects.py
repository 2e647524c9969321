"""Box objects: validation, pytree behaviour, and exact geometry against float64 numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import random_rotations

from jaxgrasp.objects import (
    Box,
    closest_point,
    face_normals,
    signed_distance,
    stack_boxes,
    surface_area,
    surface_normal,
    to_hand,
    to_local,
)


@pytest.mark.parametrize("size", [(0, 1, 1), (1, -1, 1), (1, 1, np.nan), (np.inf, 1, 1),
                                  (1, 1), (1, 1, 1, 1)])
def test_bad_size_raises(size):
    with pytest.raises(ValueError, match="size"):
        Box(size=size)


@pytest.mark.parametrize("rotation, match", [
    (np.eye(2), "shape"), (2 * np.eye(3), "orthonormal"), (np.diag([1.0, 1, -1]), "reflection"),
    (np.full((3, 3), np.nan), "finite"),
])
def test_bad_rotation_raises(rotation, match):
    with pytest.raises(ValueError, match=match):
        Box(size=(1, 1, 1), rotation=rotation)


def test_bad_position_raises():
    with pytest.raises(ValueError, match="position"):
        Box(size=(1, 1, 1), position=(0, np.inf, 0))
    with pytest.raises(ValueError, match="position"):
        Box(size=(1, 1, 1), position=(0, 0))


def test_defaults_and_dtype():
    b = Box(size=(2, 4, 6))
    np.testing.assert_allclose(b.half_extents, [1, 2, 3])
    np.testing.assert_allclose(b.rotation, np.eye(3))
    np.testing.assert_allclose(b.position, 0)
    assert b.size.dtype == jnp.float32
    assert float(surface_area(b)) == 2 * (8 + 24 + 12)
    assert "Box(" in repr(b)


def test_pytree_jit_vmap_and_tracers_skip_validation():
    b = Box(size=(1, 2, 3), position=(1, 0, 0))
    leaves, tree = jax.tree.flatten(b)
    assert len(leaves) == 3
    b2 = jax.tree.unflatten(tree, leaves)
    np.testing.assert_allclose(b2.size, b.size)
    # tracers: construction inside jit is not validated (and does not fail)
    make = jax.jit(lambda s: Box(size=s, position=jnp.zeros(3)).half_extents)
    np.testing.assert_allclose(make(jnp.array([2.0, 2.0, 2.0])), 1.0)
    # vmap over a stacked batch of boxes
    boxes = stack_boxes([Box(size=(2, 2, 2)), Box(size=(4, 4, 4), position=(1, 0, 0))])
    assert boxes.size.shape == (2, 3)
    d = jax.vmap(signed_distance, in_axes=(0, None))(boxes, jnp.zeros(3))
    np.testing.assert_allclose(d, [-1.0, -1.0])
    d = jax.jit(signed_distance)(b, jnp.array([3.0, 0.0, 0.0]))
    np.testing.assert_allclose(d, 1.5)


def _sdf_ref(size, pos, rot, x):
    h = np.asarray(size) / 2
    p = rot.T @ (x - pos)
    q = np.abs(p) - h
    if np.all(q <= 0):
        return -np.min(h - np.abs(p))
    return np.linalg.norm(np.maximum(q, 0))


def test_signed_distance_closest_point_normal_random_poses():
    rng = np.random.default_rng(0)
    n = 200
    sizes = rng.uniform(0.2, 3, (n, 3))
    pos = rng.uniform(-2, 2, (n, 3))
    rots = random_rotations(n, 1)
    pts = pos + rng.normal(size=(n, 3)) * 1.5
    boxes = Box(sizes, pos, rots)
    sd = jax.vmap(signed_distance)(boxes, jnp.asarray(pts, jnp.float32))
    cp = jax.vmap(closest_point)(boxes, jnp.asarray(pts, jnp.float32))
    nrm = jax.vmap(surface_normal)(boxes, jnp.asarray(pts, jnp.float32))
    ref = np.array([_sdf_ref(sizes[i], pos[i], rots[i], pts[i]) for i in range(n)])
    np.testing.assert_allclose(sd, ref, atol=2e-5)
    # closest point is on the surface at distance |sdf|
    on_surface = jax.vmap(signed_distance)(boxes, cp)
    np.testing.assert_allclose(on_surface, 0, atol=3e-5)
    np.testing.assert_allclose(np.linalg.norm(pts - np.asarray(cp), axis=-1), np.abs(ref),
                               atol=3e-5)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1, atol=1e-5)
    # outside: the normal points from the closest point to the point
    out = ref > 1e-3
    expect = (pts - np.asarray(cp))[out] / ref[out, None]
    np.testing.assert_allclose(np.asarray(nrm)[out], expect, atol=1e-4)


def test_local_frame_roundtrip_and_face_normals():
    rot = random_rotations(1, 5)[0]
    b = Box(size=(1, 2, 3), position=(0.5, -1, 2), rotation=rot)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(5, 3)), jnp.float32)
    np.testing.assert_allclose(jax.jit(lambda b, x: to_hand(b, to_local(b, x)))(b, x), x,
                               atol=1e-5)
    n = np.asarray(jax.jit(face_normals)(b))
    np.testing.assert_allclose(n[0], rot[:, 0], atol=1e-6)
    np.testing.assert_allclose(n[3], -rot[:, 1], atol=1e-6)
    # centre of face +z (local) has sdf 0 and normal = rot[:, 2]
    c = rot @ np.array([0, 0, 1.5]) + np.array([0.5, -1, 2])
    assert abs(float(jax.jit(signed_distance)(b, jnp.asarray(c)))) < 1e-5
    np.testing.assert_allclose(jax.jit(surface_normal)(b, jnp.asarray(c)), rot[:, 2], atol=1e-5)


def test_geometry_never_nan_at_centre_faces_edges_corners():
    b = Box(size=(2, 2, 2))
    pts = jnp.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 1], [2, 2, 2], [-1, 0.3, 0]],
                    jnp.float32)
    for fn in (signed_distance, closest_point, surface_normal):
        assert np.all(np.isfinite(np.asarray(jax.jit(fn)(b, pts))))


# ----------------------------------------------------------------------------- the interface


def _rect_dist_ref(size, pos, rot, x):
    """``[6]`` float64 distances from ``x`` to the six face rectangles (+x, -x, +y, ...)."""
    h = np.asarray(size, float) / 2
    p = rot.T @ (x - pos)
    out = []
    for a in range(3):
        for s in (1.0, -1.0):
            q = np.clip(p, -h, h)
            q[a] = s * h[a]
            out.append(np.linalg.norm(p - q))
    return np.array(out)


def _random_boxes(n, seed):
    rng = np.random.default_rng(seed)
    sizes = rng.uniform(0.3, 3, (n, 3))
    pos = rng.uniform(-2, 2, (n, 3))
    rots = random_rotations(n, seed + 1)
    # centres near a face, an edge or a corner, and random radii
    cents = np.zeros((n, 3))
    radius = rng.uniform(0.1, 1.0, n)
    for i in range(n):
        h = sizes[i] / 2
        loc = rng.uniform(-1, 1, 3) * h
        for a in rng.choice(3, i % 3 + 1, replace=False):
            loc[a] = rng.choice([-1, 1]) * h[a]
        cents[i] = rots[i] @ (loc + rng.normal(size=3) * radius[i] * 0.5) + pos[i]
    return sizes, pos, rots, cents, radius


def test_box_is_a_grasp_object_and_methods_equal_functions():
    from jaxgrasp.objects import GraspObject, contact_planes, sphere_area

    b = Box(size=(1, 2, 3), position=(0.5, -1, 2), rotation=random_rotations(1, 3)[0])
    assert isinstance(b, GraspObject)
    x = jnp.asarray(np.random.default_rng(4).normal(size=(7, 3)) * 2, jnp.float32)
    np.testing.assert_array_equal(b.signed_distance(x), signed_distance(b, x))
    np.testing.assert_array_equal(b.closest_point(x), closest_point(b, x))
    np.testing.assert_array_equal(b.surface_normal(x), surface_normal(b, x))
    np.testing.assert_array_equal(b.sphere_area(x, 0.5), sphere_area(b, x, 0.5))
    np.testing.assert_array_equal(b.contact_planes(x, 0.5), contact_planes(b, x, 0.5))
    np.testing.assert_array_equal(b.center, b.position)
    np.testing.assert_allclose(b.torque_scale(), np.linalg.norm([0.5, 1.0, 1.5]), rtol=1e-6)


def test_contact_planes_against_float64_face_distances():
    from jaxgrasp.objects import contact_planes

    sizes, pos, rots, cents, radius = _random_boxes(150, 20)
    boxes = Box(sizes, pos, rots)
    depth = 0.02
    got = np.asarray(jax.jit(jax.vmap(contact_planes, in_axes=(0, 0, 0, None)))(
        boxes, jnp.asarray(cents, jnp.float32), jnp.asarray(radius, jnp.float32), depth))
    d = np.array([_rect_dist_ref(sizes[i], pos[i], rots[i], cents[i]) for i in range(150)])
    reach = (radius - depth)[:, None]
    clear = np.all(np.abs(d - reach) > 1e-4, axis=1)  # away from float32 ties
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(got[clear], np.sum(d < reach, axis=1)[clear])
    # one plane on a face centre, two on an edge, three on a corner (radius 0.3, unit cube)
    b = Box((1.0, 1.0, 1.0))
    pts = jnp.array([[0.5, 0, 0], [0.5, 0.5, 0], [0.5, 0.5, 0.5], [1.0, 0, 0]], jnp.float32)
    np.testing.assert_array_equal(contact_planes(b, pts, 0.3), [1.0, 2.0, 3.0, 0.0])


def test_sphere_query_matches_point_queries_and_float64():
    """The fitness's component-form query agrees with the array point queries and float64:
    signed distance, squared surface distance, planes in reach, both sphere-area forms and
    the touched face's normal split of the distal direction; vmap == plain calls."""
    from _reference import sphere_area_ref

    sizes, pos, rots, cents, radius = _random_boxes(40, 21)
    rng = np.random.default_rng(22)
    # three spheres per box: the feature centre and two random neighbours
    tips = cents[:, None] + rng.normal(size=(40, 3, 3)) * 0.3
    tips[:, 0] = cents
    dirs = rng.normal(size=(40, 3, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    thick = np.maximum(sizes, 2.0 * radius[:, None])  # every half extent >= the radius
    boxes = Box(thick, pos, rots)

    def queries(box, t, u, r):
        c = lambda v: (v[:, 0], v[:, 1], v[:, 2])
        q = box.sphere_query(c(t), c(u), r)
        reach2 = jnp.square(jnp.maximum(q.radius - 0.01, 0.0))
        return dict(sdf=box.query_signed_distance(q), d2=box.query_surface_distance2(q),
                    planes=box.query_planes_within(q, reach2),
                    six=box.query_sphere_area(q, r), near=box.query_sphere_area(q, r, True),
                    split=jnp.stack(box.query_normal_split(q), -1),
                    point_sdf=box.signed_distance(t),
                    point_planes=box.contact_planes(t, r, 0.01))

    args = (boxes, jnp.asarray(tips, jnp.float32), jnp.asarray(dirs, jnp.float32),
            jnp.asarray(radius, jnp.float32))
    out = jax.jit(jax.vmap(queries))(*args)
    np.testing.assert_allclose(out["sdf"], out["point_sdf"], atol=1e-6)
    np.testing.assert_allclose(out["d2"], np.square(out["sdf"]), rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(out["planes"], out["point_planes"])
    np.testing.assert_allclose(out["near"], out["six"], rtol=1e-5, atol=1e-6)
    ref = np.array([sum(sphere_area_ref(thick[i], pos[i], rots[i], tips[i, f], radius[i])
                        for f in range(3)) for i in range(40)])
    np.testing.assert_allclose(out["six"], ref, rtol=2e-4, atol=2e-5)
    # the nearest face's normal: (u . n)^2 + |u - (u . n) n|^2 = |u|^2 = 1
    split = np.asarray(out["split"])
    np.testing.assert_allclose(split.sum(-1), 1.0, atol=1e-5)
    for i in range(40):
        for f in range(3):
            d = _rect_dist_ref(thick[i], pos[i], rots[i], tips[i, f])
            if np.sort(d)[1] - d.min() < 1e-4:
                continue  # a tie between faces: the query picks the largest angle
            n = rots[i][:, int(np.argmin(d)) // 2]
            np.testing.assert_allclose(split[i, f, 0], np.dot(dirs[i, f], n) ** 2, atol=1e-5)
    one = jax.tree.map(lambda x: x[3], args)
    plain = queries(*one)
    for k, v in plain.items():
        np.testing.assert_allclose(v, out[k][3], rtol=1e-5, atol=1e-6, err_msg=k)


def test_segment_queries_with_end_trim_against_sampling():
    rot = random_rotations(1, 8)[0]
    b = Box(size=(1.0, 2.0, 0.6), position=(0.3, -0.2, 1.0), rotation=rot)
    rng = np.random.default_rng(9)
    a = rng.uniform(-2, 2, (300, 3)) + [0.3, -0.2, 1.0]
    e = rng.uniform(-2, 2, (300, 3)) + [0.3, -0.2, 1.0]
    trim = 0.25
    c = lambda v: tuple(jnp.asarray(v[:, i], jnp.float32) for i in range(3))
    gap2 = np.asarray(jax.jit(lambda a, e: b.segment_gap2_c(a, e, trim))(c(a), c(e)))
    signed = np.asarray(jax.jit(lambda a, e: b.segment_signed_distance_c(a, e, trim))(c(a), c(e)))
    length = np.linalg.norm(e - a, axis=1, keepdims=True)
    end = a + np.maximum(1 - trim / length, 0) * (e - a)
    t = np.linspace(0, 1, 4001)[:, None, None]
    pts = a[None] + t * (end - a)[None]
    ref = np.array([min(_sdf_ref(b.size, np.asarray(b.position), rot, p) for p in pts[:, i])
                    for i in range(0, 300, 10)])
    np.testing.assert_allclose(np.sqrt(gap2[::10]), np.maximum(ref, 0), atol=1e-3)
    np.testing.assert_allclose(signed[::10], ref, atol=2e-3)


def test_fingertip_contacts_and_geometry():
    rot = random_rotations(1, 12)[0]
    b = Box(size=(1.0, 2.0, 3.0), position=(0.5, -1, 2), rotation=rot)
    x = jnp.asarray(np.random.default_rng(5).normal(size=(20, 3)) * 2 + [0.5, -1, 2],
                    jnp.float32)
    points, normals, active = jax.jit(lambda x: b.fingertip_contacts(x, 0.4, 0.0))(x)
    np.testing.assert_allclose(points, closest_point(b, x), atol=1e-5)
    outside = np.asarray(signed_distance(b, x)) > 1e-3
    np.testing.assert_allclose(np.asarray(normals)[outside],
                               -np.asarray(surface_normal(b, x))[outside], atol=1e-5)
    np.testing.assert_array_equal(active, np.asarray(signed_distance(b, x)) < 0.4)
    g = b.geometry()
    assert g.kind == "box" and g.label == "box 1 x 2 x 3 in"
    np.testing.assert_allclose(signed_distance(b, jnp.asarray(g.vertices, jnp.float32)), 0,
                               atol=1e-5)
    # faces are counter-clockwise seen from outside: their normals are the face normals
    normals6 = np.asarray(face_normals(b))
    for idx in g.faces:
        v = g.vertices[idx]
        n = np.cross(v[1] - v[0], v[2] - v[0])
        n /= np.linalg.norm(n)
        assert np.max(normals6 @ n) > 1 - 1e-6


def test_fast_atan2_and_pseudo_angle_against_numpy():
    from jaxgrasp.geometry import atan2, pseudo_angle

    rng = np.random.default_rng(0)
    vals = np.concatenate([rng.normal(size=4000) * 10.0 ** rng.uniform(-6, 3, 4000),
                           [0.0, -0.0, 1.0, -1.0, 1e-30, -1e-30]]).astype(np.float32)
    y, x = np.meshgrid(vals[::40], vals[::40])
    y, x = np.concatenate([y.ravel(), vals]), np.concatenate([x.ravel(), vals[::-1]])
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    got = np.asarray(jax.jit(atan2)(jnp.asarray(y), jnp.asarray(x)))
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, ref, rtol=0, atol=5e-7)
    assert np.array_equal(np.signbit(got), np.signbit(ref))  # IEEE signed zeros and +-pi
    # the pseudo-angle orders points as atan2 does (to float32 rounding of near-ties);
    # (0, 0) -> 0 whatever the zeros' signs
    key = np.asarray(jax.jit(pseudo_angle)(jnp.asarray(y), jnp.asarray(x)), np.float64)
    zero = (x == 0.0) & (y == 0.0)
    order = np.argsort(key[~zero], kind="stable")
    assert np.all(np.diff(ref[~zero][order]) >= -1e-6)
    assert np.all(key[zero] == 0.0)
    assert float(pseudo_angle(jnp.float32(0.0), jnp.float32(0.0))) == 0.0


def test_fast_sincos_acos_asin_against_numpy():
    from jaxgrasp.geometry import acos, asin, sincos

    rng = np.random.default_rng(1)
    x = np.concatenate([np.linspace(-20.0, 20.0, 200001), rng.uniform(-1e4, 1e4, 20000),
                        [0.0, -0.0, np.pi / 4, np.pi / 2, np.pi]]).astype(np.float32)
    s, c = jax.jit(sincos)(jnp.asarray(x))
    x64 = x.astype(np.float64)
    np.testing.assert_allclose(np.asarray(s), np.sin(x64), rtol=0, atol=2e-7)
    np.testing.assert_allclose(np.asarray(c), np.cos(x64), rtol=0, atol=2e-7)
    u = np.concatenate([np.linspace(-1.0, 1.0, 200001), [-1.5, 1.5, 0.999999, -0.999999]])
    u = u.astype(np.float32)
    u64 = np.clip(u.astype(np.float64), -1.0, 1.0)
    # within a few float32 steps of the argument: arccos' slope is unbounded at +-1
    tol = 4e-7 + 2e-7 / np.sqrt(np.maximum(1.0 - u64 * u64, 1e-14))
    assert np.all(np.abs(np.asarray(jax.jit(acos)(jnp.asarray(u))) - np.arccos(u64)) <= tol)
    assert np.all(np.abs(np.asarray(jax.jit(asin)(jnp.asarray(u))) - np.arcsin(u64)) <= tol)
