"""Primitives (sphere, cylinder, capsule, ellipsoid): exact geometry against float64 brute
force, sphere areas within 2 % of pi R^2, the contact-plane rule, jit/vmap, the fitness."""

import functools
import math
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import closest_point_ref, patch_area_in_ball_ref, random_rotations, shape_patches

from jaxgrasp import shapes
from jaxgrasp.objects import GraspObject
from jaxgrasp.shapes import Capsule, Cylinder, Ellipsoid, Sphere

ROT = random_rotations(1, 11)[0]
POS = np.array([0.3, -0.2, 3.0])
SHAPES = {
    "sphere": (lambda: Sphere(1.2, POS), (1.2, 1.2, 1.2)),
    "cylinder": (lambda: Cylinder(1.0, 3.0, POS, ROT), (1.0, 3.0)),
    "capsule": (lambda: Capsule(0.8, 2.0, POS, ROT), (0.8, 2.0)),
    "ellipsoid": (lambda: Ellipsoid((1.0, 1.6, 2.2), POS, ROT), (1.0, 1.6, 2.2)),
}
KINDS = list(SHAPES)


def _inside_ref(kind, dims, p):
    if kind in ("sphere", "ellipsoid"):
        return np.sum((p / np.asarray(dims)) ** 2) < 1.0
    r, h = dims[0], dims[1] / 2
    if kind == "cylinder":
        return np.hypot(p[0], p[1]) < r and abs(p[2]) < h
    return np.linalg.norm(p - [0, 0, np.clip(p[2], -h, h)]) < r


def _surface_samples(kind, dims, n, rng):
    """Random object-frame surface points (uniform in each patch's parameters)."""
    patches = shape_patches(kind, dims)
    out = []
    for i in range(n):
        fn, _, (u0, u1), (v0, v1) = patches[i % len(patches)]
        out.append(fn(rng.uniform(u0, u1), rng.uniform(v0, v1)))
    return np.array(out)


@pytest.mark.parametrize("kind", KINDS)
def test_sdf_closest_point_normal_against_float64_brute_force(kind):
    make, dims = SHAPES[kind]
    obj = make()
    assert isinstance(obj, GraspObject)
    rng = np.random.default_rng(1)
    surf = _surface_samples(kind, dims, 30, rng)
    local = np.concatenate([surf + rng.normal(size=surf.shape) * 0.4,
                            rng.uniform(-1, 1, (10, 3)) * np.max(dims)])
    pts = local @ ROT.T + POS if kind != "sphere" else local + POS
    rot = ROT if kind != "sphere" else np.eye(3)
    x = jnp.asarray(pts, jnp.float32)
    sdf = np.asarray(jax.jit(obj.signed_distance)(x))
    cp = np.asarray(jax.jit(obj.closest_point)(x))
    nrm = np.asarray(jax.jit(obj.surface_normal)(x))
    patches = shape_patches(kind, dims)
    for i, p in enumerate(local):
        ref_c, ref_d = closest_point_ref(patches, p)
        ref_sdf = -ref_d if _inside_ref(kind, dims, p) else ref_d
        assert abs(sdf[i] - ref_sdf) < 5e-5, (i, sdf[i], ref_sdf)
        got_c = rot.T @ (cp[i] - POS)
        # the closest point is on the surface at the reference distance (ties: any of them)
        assert abs(np.linalg.norm(got_c - p) - ref_d) < 5e-5
        _, on = closest_point_ref(patches, got_c)
        assert on < 5e-5
        n = rot.T @ nrm[i]
        assert abs(np.linalg.norm(n) - 1) < 1e-5
        if ref_d > 1e-3:  # the normal is (x - closest) / distance, pointing outward
            expect = (p - got_c) / ref_d * (-1 if ref_sdf < 0 else 1)
            np.testing.assert_allclose(n, expect, atol=2e-4)


def _area_cases(kind, dims, n, seed):
    rng = np.random.default_rng(seed)
    surf = _surface_samples(kind, dims, n, rng)
    radius = rng.uniform(0.375, 0.5, n)
    offset = rng.normal(size=(n, 3))
    offset *= (rng.uniform(0, 0.9, n) * radius / np.linalg.norm(offset, axis=1))[:, None]
    cents = surf + offset
    if kind == "cylinder":  # rims too
        r, h = dims[0], dims[1] / 2
        ang = rng.uniform(0, 2 * np.pi, 6)
        rims = np.stack([r * np.cos(ang), r * np.sin(ang), h * rng.choice([-1, 1], 6)], -1)
        cents[:6] = rims + offset[:6]
    return cents, radius


@pytest.mark.parametrize("kind", KINDS)
def test_sphere_area_within_two_percent_of_pi_r2(kind):
    make, dims = SHAPES[kind]
    obj = make()
    cents, radius = _area_cases(kind, dims, 24, 3)
    rot = ROT if kind != "sphere" else np.eye(3)
    x = jnp.asarray(cents @ rot.T + POS, jnp.float32)
    got = np.asarray(jax.jit(obj.sphere_area)(x, jnp.asarray(radius, jnp.float32)))
    patches = shape_patches(kind, dims)
    err = []
    for i in range(len(cents)):
        ref = patch_area_in_ball_ref(patches, cents[i], radius[i])
        err.append(abs(got[i] - ref) / (math.pi * radius[i] ** 2))
    assert max(err) < 0.02, (kind, max(err))


def test_sphere_area_special_values():
    s = Sphere(1.0)
    np.testing.assert_allclose(s.sphere_area(jnp.array([1.0, 0, 0]), 0.5), math.pi * 0.25,
                               rtol=1e-5)
    np.testing.assert_allclose(s.sphere_area(jnp.zeros(3), 2.0), 4 * math.pi, rtol=1e-6)
    assert float(s.sphere_area(jnp.zeros(3), 0.5)) == 0.0
    # whole surfaces inside a large sphere
    c = Cylinder(1.0, 3.0)
    np.testing.assert_allclose(c.sphere_area(jnp.zeros(3), 5.0), 8 * math.pi, rtol=1e-5)
    k = Capsule(1.0, 3.0)
    np.testing.assert_allclose(k.sphere_area(jnp.zeros(3), 5.0), 10 * math.pi, rtol=1e-5)
    from scipy.special import elliprg

    e = Ellipsoid((1.0, 1.5, 2.0))
    total = 4 * math.pi * 3.0 * elliprg(1, 1 / 1.5**2, 1 / 4)
    np.testing.assert_allclose(e.sphere_area(jnp.zeros(3), 5.0), total, rtol=1e-3)


def test_contact_planes_rule():
    r = 0.4
    c = Cylinder(1.0, 2.0)
    pts = jnp.array([[1.0, 0, 0], [0, 0, 1.0], [1.0, 0, 1.0], [0.7071, 0.7071, -1.0],
                     [2.0, 0, 0]], jnp.float32)
    np.testing.assert_array_equal(c.contact_planes(pts, r), [1, 1, 2, 2, 0])
    for obj in (Sphere(1.0), Capsule(1.0, 2.0), Ellipsoid((1.0, 1.5, 2.0))):
        p = jnp.array([[1.0, 0, 0], [0.0, 0, 0], [3.0, 0, 0]], jnp.float32)
        np.testing.assert_array_equal(obj.contact_planes(p, r), [1, 0, 0])
    # a capsule's side-hemisphere seam is smooth: one plane
    np.testing.assert_array_equal(Capsule(1.0, 2.0).contact_planes(
        jnp.array([[1.0, 0, 1.0]]), r), [1])


def test_fingertip_contacts_and_margin():
    c = Cylinder(1.0, 2.0)
    tips = jnp.array([[1.3, 0, 0], [0, 0, 1.5], [1.2, 0, 1.2], [5.0, 0, 0]], jnp.float32)
    pts, nrm, act = c.fingertip_contacts(tips, 0.375)
    np.testing.assert_allclose(pts[:2], [[1, 0, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(nrm[:2], [[-1, 0, 0], [0, 0, -1]], atol=1e-6)
    np.testing.assert_array_equal(act, [True, False, True, False])
    m = c.contact_margin(tips)
    np.testing.assert_allclose(m[:3], [1.0, 1.0, 0.0], atol=1e-6)
    assert float(Sphere(1.0).contact_margin(tips)[0]) >= 0.2


@pytest.mark.parametrize("kind", KINDS)
def test_segment_distances(kind):
    obj = SHAPES[kind][0]()
    rng = np.random.default_rng(4)
    a = rng.normal(size=(20, 3)) * 2 + POS
    b = a + rng.normal(size=(20, 3))
    ac = tuple(jnp.asarray(a[:, i], jnp.float32) for i in range(3))
    bc = tuple(jnp.asarray(b[:, i], jnp.float32) for i in range(3))
    got = np.asarray(jax.jit(obj.segment_signed_distance_c)(ac, bc))
    t = np.linspace(0, 1, 2001)
    seg = a[:, None] + t[None, :, None] * (b - a)[:, None]
    ref = np.asarray(obj.signed_distance(jnp.asarray(seg, jnp.float32))).min(axis=1)
    np.testing.assert_allclose(got, ref, atol=2e-3)
    assert np.all(got <= ref + 1e-5)
    gap2 = np.asarray(obj.segment_gap2_c(ac, bc))
    np.testing.assert_allclose(gap2, np.maximum(got, 0) ** 2, atol=1e-5)


def test_golden_search_forms_agree():
    """The golden-section search's two forms (a loop on a CPU, unrolled on other devices)
    give the same minima, within the search's resolution of a brute-force one, and the
    cylinder's segment distances agree under either form."""
    rng = np.random.default_rng(5)
    c = jnp.asarray(rng.uniform(-0.5, 1.5, 64), jnp.float32)  # minima inside and outside
    k = jnp.asarray(rng.uniform(0.5, 4.0, 64), jnp.float32)
    f = lambda t: k * jnp.abs(t - c) ** 1.5 + 0.25 * t  # convex: unimodal on [0, 1]
    loop = jax.jit(lambda: shapes._golden_min(f, unroll=False))()
    unrolled = jax.jit(lambda: shapes._golden_min(f, unroll=True))()
    np.testing.assert_allclose(loop, unrolled, atol=1e-6)
    t = np.linspace(0.0, 1.0, 200001)[:, None]
    ref = np.min(np.asarray(k) * np.abs(t - np.asarray(c)) ** 1.5 + 0.25 * t, axis=0)
    np.testing.assert_allclose(loop, ref, atol=1e-4)
    assert np.all(np.asarray(loop) >= ref - 1e-6)

    obj = SHAPES["cylinder"][0]()
    a = rng.normal(size=(64, 3)) * 2 + POS
    b = a + rng.normal(size=(64, 3))
    ac = tuple(jnp.asarray(a[:, i], jnp.float32) for i in range(3))
    bc = tuple(jnp.asarray(b[:, i], jnp.float32) for i in range(3))
    got, golden = {}, shapes._golden_min
    for unroll in (False, True):
        with mock.patch("jaxgrasp.shapes._golden_min", functools.partial(golden, unroll=unroll)):
            # a new function per form: jit would reuse the bound method's first trace
            got[unroll] = np.asarray(jax.jit(lambda a, b: obj.segment_signed_distance_c(a, b))(
                ac, bc))
    np.testing.assert_allclose(got[True], got[False], atol=1e-6)


def _ellipsoid_sdf_ref(radii, p):
    """Float64 signed distance to the ellipsoid ``sum (x_i / a_i)^2 = 1`` of points ``[..., 3]``
    off its coordinate planes: Eberly's root ``t`` by 200 bisections of
    ``(-a_min^2, |a y|]`` (independent of the library's steps)."""
    a = np.asarray(radii, float)
    y = np.abs(np.asarray(p, float))
    lo = np.full(y.shape[:-1], -np.min(a) ** 2)
    hi = np.linalg.norm(a * y, axis=-1)
    for _ in range(200):
        t = 0.5 * (lo + hi)
        above = np.sum((a * y / (t[..., None] + a * a)) ** 2, -1) > 1.0
        lo, hi = np.where(above, t, lo), np.where(above, hi, t)
    x = a * a * y / (0.5 * (lo + hi)[..., None] + a * a)
    d = np.linalg.norm(y - x, axis=-1)
    return np.where(np.sum((y / a) ** 2, -1) < 1.0, -d, d)


def test_ellipsoid_closest_point_near_its_medial_plane():
    # points 1e-2 .. 1e-9 in off the plane of the smallest axis, inside and just outside: the
    # root lies decades above the start of its bracket there (float32 resolution, as elsewhere)
    radii = np.array([1.0, 1.6, 2.2])
    rng = np.random.default_rng(6)
    p = rng.uniform(-1.1, 1.1, (400, 3)) * radii
    p[:, 0] = rng.choice([-1, 1], 400) * 10 ** rng.uniform(-9, -2, 400)
    p = p.astype(np.float32)
    obj = Ellipsoid(radii)
    got = np.asarray(jax.jit(obj.signed_distance)(jnp.asarray(p)))
    np.testing.assert_allclose(got, _ellipsoid_sdf_ref(radii, p), atol=5e-5)
    on = np.asarray(jax.jit(obj.closest_point)(jnp.asarray(p)), float)
    np.testing.assert_allclose(np.sqrt(np.sum((on / radii) ** 2, -1)), 1.0, atol=5e-5)


def _segment_min_ref(f, a, b, n=2001):
    """Smallest value of a convex ``f(points [..., 3])`` over segments ``a -> b`` ``[S, 3]``:
    ``n`` samples, then 60 ternary steps in float64 around the best one."""
    t = np.linspace(0.0, 1.0, n)
    vals = f(a[:, None] + t[None, :, None] * (b - a)[:, None])
    i = np.argmin(vals, 1)
    lo, hi = t[np.maximum(i - 1, 0)], t[np.minimum(i + 1, n - 1)]
    at = lambda s: f(a + s[:, None] * (b - a))
    for _ in range(60):
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        left = at(m1) < at(m2)
        lo, hi = np.where(left, lo, m1), np.where(left, m2, hi)
    return np.minimum(at(0.5 * (lo + hi)), vals.min(1))


def test_ellipsoid_segment_distance_against_float64_sampling():
    # segments that miss the ellipsoid, graze it from outside and inside, cross it, lie within
    # it, and short and zero-length ones; hand frame, some with an end trim; the smallest
    # signed distance and the outside distance within the closest point's float32 bound
    make, radii = SHAPES["ellipsoid"]
    obj = make()
    radii = np.asarray(radii)
    rng = np.random.default_rng(8)
    n = 60
    u = rng.normal(size=(n, 3))
    surf = u / np.linalg.norm(u, axis=1, keepdims=True) * radii
    nrm = surf / radii**2
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    tan = np.cross(nrm, rng.normal(size=(n, 3)))
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    off = 10 ** rng.uniform(-3.5, -0.5, (n, 1))
    start = rng.uniform(-1.0, 0.2, (n, 1)) * 2.0
    a = np.concatenate([
        rng.normal(size=(n, 3)) * radii * 1.5,                     # anywhere
        surf + off * nrm + start * tan,                             # grazing from outside
        surf - off * nrm + start * tan,                             # a shallow chord
        rng.uniform(-0.6, 0.6, (n, 3)) * radii,                     # inside
        surf + off * nrm])                                          # short and zero length
    b = np.concatenate([
        a[:n] + rng.normal(size=(n, 3)) * 1.5,
        a[n:2 * n] + 2.0 * tan, a[2 * n:3 * n] + 2.0 * tan,
        rng.uniform(-0.6, 0.6, (n, 3)) * radii,
        a[4 * n:] + rng.normal(size=(n, 3)) * 1e-3 * (rng.random((n, 1)) < 0.7)])
    trim = np.where(rng.random(len(a)) < 0.3, rng.uniform(0.0, 0.5, len(a)), 0.0)
    length = np.linalg.norm(b - a, axis=1, keepdims=True)
    keep = np.maximum(1.0 - trim[:, None] / np.maximum(length, 1e-9), 0.0)
    hand_a = (a @ ROT.T + POS).astype(np.float32)
    hand_b = (b @ ROT.T + POS).astype(np.float32)
    la = (hand_a.astype(float) - POS) @ ROT                         # the float32 inputs' frame
    lb = (hand_b.astype(float) - POS) @ ROT
    ref = _segment_min_ref(lambda x: _ellipsoid_sdf_ref(radii, x), la, la + keep * (lb - la))
    comp = lambda v: tuple(jnp.asarray(v[:, i]) for i in range(3))
    trim32 = jnp.asarray(trim, jnp.float32)
    signed = np.asarray(jax.jit(obj.segment_signed_distance_c)(comp(hand_a), comp(hand_b),
                                                                 trim32))
    gap2 = np.asarray(jax.jit(obj.segment_gap2_c)(comp(hand_a), comp(hand_b), trim32))
    np.testing.assert_allclose(signed, ref, atol=5e-5)
    np.testing.assert_allclose(np.sqrt(gap2), np.maximum(ref, 0.0), atol=5e-5)
    assert np.any(ref < 0) and np.any((ref > 0) & (ref < 1e-2))   # both kinds were tested


@pytest.mark.parametrize("kind", KINDS)
def test_jit_vmap_equal_plain_and_geometry(kind):
    obj = SHAPES[kind][0]()
    x = jnp.asarray(np.random.default_rng(5).normal(size=(6, 3)) + POS, jnp.float32)
    plain = obj.sphere_area(x, 0.45)
    np.testing.assert_allclose(jax.jit(lambda o, x: o.sphere_area(x, 0.45))(obj, x), plain,
                               rtol=1e-5, atol=1e-6)
    batch = jax.tree.map(lambda *v: jnp.stack(v), obj, obj)
    vm = jax.vmap(lambda o: o.signed_distance(x))(batch)
    np.testing.assert_allclose(vm[1], obj.signed_distance(x), atol=1e-6)
    g = obj.geometry()
    assert g.kind == kind and g.volume > 0 and len(g.faces) > 10
    assert np.all(np.isfinite(g.vertices))
    # drawing vertices lie on the surface
    np.testing.assert_allclose(obj.signed_distance(jnp.asarray(g.vertices, jnp.float32)), 0,
                               atol=1e-4)
    leaves, tree = jax.tree.flatten(obj)
    assert type(jax.tree.unflatten(tree, leaves)) is type(obj)
    if hasattr(obj, "posed"):  # the wrist's re-posing: the same shape elsewhere
        moved = jax.jit(lambda o: o.posed(o.position + 1.0, o.rotation))(obj)
        np.testing.assert_allclose(moved.signed_distance(x + 1.0), obj.signed_distance(x),
                                   atol=1e-5)
    assert type(obj).__name__ in repr(obj)


@pytest.mark.parametrize("make, match", [
    (lambda: Sphere(0.0), "radius"), (lambda: Sphere(-1.0), "radius"),
    (lambda: Sphere(float("nan")), "radius"), (lambda: Cylinder(1.0, 0.0), "height"),
    (lambda: Capsule(float("inf"), 1.0), "radius"), (lambda: Ellipsoid((1, 0, 1)), "radii"),
    (lambda: Ellipsoid((1, 1)), "radii"), (lambda: Sphere(1.0, (0, np.nan, 0)), "position"),
    (lambda: Cylinder(1.0, 1.0, rotation=2 * np.eye(3)), "rotation"),
])
def test_bad_inputs_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_fitness_of_every_kind_is_finite():
    from jaxgrasp.problem import GraspProblem

    problem = GraspProblem()
    q = jax.random.uniform(jax.random.key(0), (8, *problem.genome_shape),
                           minval=problem.lower, maxval=problem.upper)
    fit = jax.jit(jax.vmap(problem.fitness, in_axes=(0, None)))
    for kind in KINDS:
        value, _ = fit(q, SHAPES[kind][0]())
        assert np.all(np.isfinite(value)), kind


@pytest.mark.parametrize("kind", [
    "sphere", *(pytest.param(k, marks=pytest.mark.slow) for k in KINDS if k != "sphere")])
def test_tiny_search(kind):
    from jaxgrasp.problem import GraspProblem

    problem = GraspProblem(obj=SHAPES[kind][0]())
    result = problem.search(10, population_size=16).run(jax.random.key(1), 10)
    assert np.isfinite(float(result.best_fitness))


def test_make_object_and_describe_object(tmp_path):
    import json

    from jaxgrasp.object_kinds import KINDS as OBJECT_KINDS
    from jaxgrasp.object_kinds import describe_object, make_object

    objs = {
        "box": make_object("box", size=(1, 2, 3), position=(0, 0, 3)),
        "sphere": make_object("sphere", radius=1.0),
        "cylinder": make_object("cylinder", radius=1.0, height=2.0, rotation=ROT),
        "capsule": make_object("capsule", radius=0.5, height=2.0),
        "ellipsoid": make_object("ellipsoid", radii=(1, 2, 3)),
    }
    path = tmp_path / "tri.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    objs["mesh"] = make_object("mesh", mesh=str(path), scale=0.5, unit="in")
    assert set(objs) == set(OBJECT_KINDS)
    for kind, obj in objs.items():
        d = describe_object(obj)
        json.dumps(d)
        assert d["type"] == kind and d["unit"] == "inch"
    assert describe_object(objs["cylinder"])["dimensions"] == {"radius": 1.0, "height": 2.0}
    assert describe_object(objs["box"])["position"] == [0, 0, 3]
    assert describe_object(objs["mesh"])["scale"] == 0.5
    with pytest.raises(ValueError, match="known kinds: box, sphere"):
        make_object("cone", radius=1)
    with pytest.raises(ValueError, match="needs radius"):
        make_object("sphere")
    with pytest.raises(ValueError, match="unexpected"):
        make_object("sphere", radius=1, size=2)
