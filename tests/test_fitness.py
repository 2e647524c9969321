"""Fitness components against float64 references (quadrature, brute force) and worked cases."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import (
    disc_rect_area_quad,
    random_rotations,
    segment_distance_ref,
    sphere_area_ref,
    triangle_angles_ref,
)

from jaxgrasp import fitness as fit
from jaxgrasp import rules
from jaxgrasp.fitness import (
    FitnessParams,
    GraspContext,
    disc_rectangle_area,
    face_areas,
    point_segment_distance2,
    segment_distance2,
    segment_hits_box,
    sphere_area,
)
from jaxgrasp.hands import salisbury_hand
from jaxgrasp.kinematics import forward_kinematics
from jaxgrasp.objects import Box, signed_distance, surface_area
from jaxgrasp.terms import sphere_query

HAND = salisbury_hand()
PI = math.pi
SPHERE_AREA = jax.jit(jax.vmap(sphere_area))
SA = jax.jit(sphere_area)
FA = jax.jit(face_areas)


# ----------------------------------------------------------------------------- helpers


def _ctx(tips, dirs, box, params=None, with_geom=True):
    params = FitnessParams() if params is None else params
    kin = forward_kinematics(HAND, jnp.zeros((3, 3)))
    kin = kin._replace(fingertips=tips, distal_directions=dirs)
    ctx = GraspContext(HAND, kin, box, params)
    return ctx._replace(geom=sphere_query(ctx)) if with_geom else ctx


@jax.jit
def _all_terms(tips, dirs, box, radius):
    # the raw geometry of every term: without the contact gate of the triangle terms
    ctx = _ctx(tips, dirs, box, FitnessParams(sphere_radius=radius, contact_gate=False))
    return {name: fn(ctx) for name, fn in fit.TERMS.items()}


def test_contact_gate_of_the_triangle_terms():
    box = Box((2.0, 2.0, 2.0))
    touching = jnp.array([[1.2, 0.0, 0.0], [-1.2, 0.5, 0.0], [0.0, -1.2, 0.3]])  # 0.2 off faces
    apart = touching.at[2].set(jnp.array([0.0, -2.0, 0.3]))  # the thumb's sphere misses
    dirs = jnp.zeros((3, 3))
    for tips, gated in ((touching, False), (apart, True)):
        on = _ctx(tips, dirs, box, FitnessParams(sphere_radius=0.5))
        off = _ctx(tips, dirs, box, FitnessParams(sphere_radius=0.5, contact_gate=False))
        assert bool(fit.all_spheres_touch(on)) == (not gated)
        if gated:
            assert float(fit.triangle_area(on)) == 0.0
            np.testing.assert_allclose(fit.angle_spread(on), fit.WORST_ANGLE_SPREAD, rtol=1e-6)
            assert float(fit.triangle_area(off)) > 1.0
        else:
            assert float(fit.triangle_area(on)) == float(fit.triangle_area(off)) > 1.0
            assert float(fit.angle_spread(on)) == float(fit.angle_spread(off))


def test_palm_rule():
    from jaxgrasp.problem import GraspProblem

    problem = GraspProblem()
    box = Box((1.0, 1.0, 1.0), position=(0.0, 0.0, 3.0))
    up = jnp.zeros((3, 3))  # fingers straight up
    flat = up.at[:, 1].set(-jnp.pi / 2)  # proximal links lying in the palm plane
    # the report's palm rule alone (XLA drops the rest of the report: a fast compile)
    palm = jax.jit(lambda q, box: problem.evaluate(q, box)["rules"]["palm"])
    assert bool(palm(up, box))
    assert not bool(palm(flat, box))


_ALL_TERMS = jax.jit(jax.vmap(_all_terms))
PAD = 128


def _pad(x, n):
    return jnp.concatenate([x, jnp.repeat(x[-1:], n - x.shape[0], axis=0)])


def ALL_TERMS(tips, dirs, boxes, radius):
    """Batched terms; the batch is padded to PAD rows so that everything compiles once."""
    n = tips.shape[0]
    assert n <= PAD
    args = jax.tree.map(lambda x: _pad(jnp.asarray(x, jnp.float32), PAD),
                        (tips, dirs, boxes, radius))
    return jax.tree.map(lambda x: x[:n], _ALL_TERMS(*args))


@jax.jit
def _eval_batch(q, box, params):
    def one(qi):
        ctx = fit.make_context(HAND, qi, box, params)
        terms = {name: fn(ctx) for name, fn in fit.TERMS.items()}
        feasible, reasons = fit.feasibility(ctx)
        return terms, feasible, reasons
    return jax.vmap(one)(q)


EVAL_PAD = 320
DEFAULT_PARAMS = FitnessParams(min_tip_separation=0.75)  # same pytree structure everywhere


def _traced(params):
    """``params`` with float32 array leaves: one pytree structure, compiled once for all."""
    return params._replace(**{k: jnp.asarray(v, jnp.float32) for k, v in
                              params._asdict().items() if v is not None and k != "finger_roles"})


def EVAL(q, box, params=DEFAULT_PARAMS):
    """Terms, feasibility and rules of genomes ``q [B, 3, 3]`` (padded: one compilation)."""
    q = jnp.asarray(q, jnp.float32)
    n = q.shape[0]
    out = _eval_batch(_pad(q, EVAL_PAD), box, _traced(params))
    return jax.tree.map(lambda x: x[:n], out)


def _feature_configs(n, seed, scale=0.5):
    """Random boxes in random poses with centres near a face (0), edge (1) or corner (2)."""
    rng = np.random.default_rng(seed)
    sizes = rng.uniform(0.3, 3, (n, 3))
    pos = rng.uniform(-2, 2, (n, 3))
    rots = random_rotations(n, seed + 1)
    radius = rng.uniform(0.1, 1.0, n)
    cents = np.zeros((n, 3))
    for i in range(n):
        h = sizes[i] / 2
        loc = rng.uniform(-1, 1, 3) * h
        for a in rng.choice(3, i % 3 + 1, replace=False):
            loc[a] = rng.choice([-1, 1]) * h[a]
        loc = loc + rng.normal(size=3) * radius[i] * scale
        cents[i] = rots[i] @ loc + pos[i]
    return sizes, pos, rots, cents, radius


# ----------------------------------------------------------------------------- sphere area


def test_disc_rectangle_area_against_quadrature_x64():
    rng = np.random.default_rng(0)
    n = 300
    r = rng.uniform(0.05, 2, n)
    x = np.sort(rng.uniform(-2.5, 2.5, (n, 2)), axis=1)
    y = np.sort(rng.uniform(-2.5, 2.5, (n, 2)), axis=1)
    ref = np.array([disc_rect_area_quad(r[i], x[i, 0], x[i, 1], y[i, 0], y[i, 1])
                    for i in range(n)])
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(disc_rectangle_area)(r**2, x[:, 0], x[:, 1], y[:, 0], y[:, 1]))
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)


def test_sphere_area_against_quadrature_x64_rotated_boxes():
    """1e-5 relative (in fact ~1e-13) against float64 quadrature, with jax x64 enabled."""
    sizes, pos, rots, cents, radius = _feature_configs(240, 10)
    ref = np.array([sphere_area_ref(sizes[i], pos[i], rots[i], cents[i], radius[i])
                    for i in range(len(radius))])
    assert (ref > 0).sum() > 200
    with jax.enable_x64(True):
        boxes = Box(sizes, pos, rots)
        got = np.asarray(jax.jit(jax.vmap(sphere_area))(boxes, jnp.asarray(cents),
                                                        jnp.asarray(radius)))
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-14)


def test_sphere_area_float32_against_quadrature():
    """float32: about 4e-6 R^2 absolute near tangency (cancellation in R^2 - d^2)."""
    sizes, pos, rots, cents, radius = _feature_configs(240, 20)
    ref = np.array([sphere_area_ref(sizes[i], pos[i], rots[i], cents[i], radius[i])
                    for i in range(len(radius))])
    got = np.asarray(SPHERE_AREA(Box(sizes, pos, rots), jnp.asarray(cents, jnp.float32),
                                 jnp.asarray(radius, jnp.float32)))
    assert got.dtype == np.float32
    assert np.all(np.abs(got - ref) <= 1e-4 * ref + 2e-5 * radius**2)


@pytest.mark.parametrize("size", [(1.0, 1.0, 6.0), (2.0, 1.5, 1.0),   # thick: near faces
                                  (0.5, 0.6, 2.0), (0.3, 0.3, 0.3)])  # thin: six faces
def test_sphere_area_term_near_face_form_against_quadrature(size):
    """The term's near-face form (a box known at trace time to be thick, or the
    ``thick_box`` promise for a traced one) and its six-face form equal the float64
    quadrature; a traced box that breaks the promise gets NaN, never a wrong area."""
    rng = np.random.default_rng(3)
    rot = random_rotations(1, 11)[0]
    box = Box(size=size, position=(0.2, -0.1, 3.0), rotation=rot)
    radius = np.array([0.375, 0.3, 0.45])
    tips = np.array([0.2, -0.1, 3.0]) + rng.uniform(-1.0, 1.0, (64, 3, 3)) * (
        np.asarray(size) / 2 + 0.45)
    ref = np.array([[sphere_area_ref(size, box.position, rot, t[f], radius[f]) for f in range(3)]
                    for t in tips]).sum(axis=1)
    assert (ref > 0).mean() > 0.5
    thick = min(size) / 2 >= radius.max()
    assert fit.thick_box(box, radius) == thick
    dirs = jnp.zeros((3, 3))

    def term(tips, box, promise):
        params = FitnessParams(sphere_radius=jnp.asarray(radius, jnp.float32), thick_box=promise)
        return fit.sphere_area_term(_ctx(tips, dirs, box, params))

    tips32 = jnp.asarray(tips, jnp.float32)
    known = jax.jit(jax.vmap(lambda t: term(t, box, False)))(tips32)  # box a constant
    six = jax.jit(jax.vmap(term, in_axes=(0, None, None)), static_argnums=2)(tips32, box, False)
    promised = jax.jit(jax.vmap(term, in_axes=(0, None, None)),
                       static_argnums=2)(tips32, box, True)
    tol = dict(rtol=1e-4, atol=3e-5)
    np.testing.assert_allclose(known, ref, **tol)
    np.testing.assert_allclose(six, ref, **tol)
    if thick:
        np.testing.assert_allclose(promised, ref, **tol)
        np.testing.assert_allclose(known, six, rtol=2e-6, atol=2e-6)
    else:
        assert np.all(np.isnan(promised))


POSES = [
    (np.zeros(3), np.eye(3)),
    (np.array([0.3, -1.2, 2.0]), random_rotations(1, 7)[0]),
]


@pytest.mark.parametrize("position, rotation", POSES)
def test_sphere_area_hand_worked(position, rotation):
    size = np.array([2.0, 3.0, 4.0])
    h = size / 2
    box = Box(size, position, rotation)
    r = 0.5
    local = np.array([
        [h[0], 0, 0],            # face centre            -> pi r^2
        [0, 0, -h[2]],           # other face centre      -> pi r^2
        [h[0], h[1], 0],         # edge midpoint          -> pi r^2 (two half discs)
        [-h[0], 0, h[2]],        # another edge           -> pi r^2
        [h[0], h[1], h[2]],      # corner                 -> 3 pi r^2 / 4
        [-h[0], -h[1], h[2]],    # another corner
        [h[0] + r, 0, 0],        # tangent from outside   -> 0
        [h[0] + 2 * r, 0, 0],    # far                    -> 0
        [0, 0, 0],               # deep inside            -> 0 (r < all half extents)
        [h[0] - 0.3, 0, 0],      # inside near a face     -> pi (r^2 - 0.09)
    ])
    expect = [PI * r * r] * 4 + [0.75 * PI * r * r] * 2 + [0, 0, 0, PI * (r * r - 0.09)]
    cents = local @ rotation.T + position
    got = SA(box, jnp.asarray(cents, jnp.float32), r)
    np.testing.assert_allclose(got, expect, rtol=2e-5, atol=2e-6)
    # a sphere containing the whole box: the whole surface area
    big = SA(box, jnp.asarray(position, jnp.float32), 10.0)
    np.testing.assert_allclose(big, float(surface_area(box)), rtol=1e-6)


def test_sphere_area_shapes_and_per_finger_radius():
    box = Box((2, 2, 2))
    c = jnp.asarray(np.random.default_rng(1).normal(size=(4, 5, 3)), jnp.float32)
    assert jax.eval_shape(sphere_area, box, c, 0.5).shape == (4, 5)
    assert jax.eval_shape(face_areas, box, c, 0.5).shape == (4, 5, 6)
    c = c.reshape(20, 3)[:10]
    radii = jnp.linspace(0.1, 1.0, 10)
    per = SA(box, c, radii)
    for i in (2, 7):
        np.testing.assert_allclose(per[i], SA(box, c, radii[i])[i], rtol=1e-6)
    np.testing.assert_allclose(jnp.sum(FA(box, c, 0.5), -1), SA(box, c, 0.5), rtol=1e-6)
    # plain (un-jitted) call agrees with jit
    np.testing.assert_allclose(sphere_area(box, c, 0.5), SA(box, c, 0.5), rtol=1e-6)


# ----------------------------------------------------------------------------- triangle


def test_triangle_area_and_angle_spread_against_reference():
    rng = np.random.default_rng(2)
    n = 100
    tips = rng.normal(size=(n, 3, 3)) * 2
    dirs = np.tile([0.0, 0, 1], (n, 3, 1))
    boxes = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), Box((1, 1, 1)))
    out = ALL_TERMS(jnp.asarray(tips, jnp.float32), jnp.asarray(dirs, jnp.float32), boxes,
                    jnp.full(n, 0.5))
    area_ref = 0.5 * np.linalg.norm(np.cross(tips[:, 1] - tips[:, 0], tips[:, 2] - tips[:, 0]),
                                    axis=-1)
    spread_ref = np.array([np.std(triangle_angles_ref(*t)) for t in tips])
    np.testing.assert_allclose(out["triangle_area"], area_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["angle_spread"], spread_ref, atol=2e-5)


def test_equilateral_and_degenerate_triangles():
    rot = random_rotations(1, 3)[0]
    ang = np.array([0, 2 * PI / 3, 4 * PI / 3])
    eq = np.stack([np.cos(ang), np.sin(ang), np.zeros(3)], -1) * 1.3 @ rot.T + [0.2, 0.1, 2.0]
    line = np.array([[0, 0, 0], [1, 1, 1], [3, 3, 3.0]])
    coincident = np.array([[1, 2, 3], [1, 2, 3], [0, 0, 0.0]])
    same = np.ones((3, 3))
    tips = jnp.asarray(np.stack([eq, line, coincident, same]), jnp.float32)
    boxes = jax.tree.map(lambda x: jnp.broadcast_to(x, (4, *x.shape)), Box((1, 1, 1)))
    out = ALL_TERMS(tips, jnp.zeros((4, 3, 3)), boxes, jnp.full(4, 0.5))
    assert float(out["angle_spread"][0]) < 1e-3
    np.testing.assert_allclose(out["triangle_area"][0], 3 * math.sqrt(3) / 4 * 1.3**2, rtol=1e-5)
    worst = PI * math.sqrt(2) / 3  # angles (0, 0, pi)
    np.testing.assert_allclose(out["angle_spread"][1:], worst, rtol=1e-5)
    np.testing.assert_allclose(out["triangle_area"][1:], 0, atol=1e-6)
    for v in out.values():
        assert np.all(np.isfinite(np.asarray(v)))


# ----------------------------------------------------------------------------- planes, raccoon


@pytest.mark.parametrize("position, rotation", POSES)
def test_contact_planes_and_raccoon_hand_worked(position, rotation):
    size = np.array([2.0, 3.0, 4.0])
    h = size / 2
    box = Box(size, position, rotation)
    r = 0.5
    to_hand = lambda v: np.asarray(v) @ rotation.T
    cases = [
        # (local tip, local direction, planes, raccoon angle)
        ([h[0], 0, 0], [-1, 0, 0], 1, PI / 2),                        # perpendicular into +x
        ([h[0], 0, 0], [0, 1, 0], 1, 0.0),                            # parallel to the face
        ([0, 0, h[2] + 0.2], [0, -1 / math.sqrt(2), -1 / math.sqrt(2)], 1, PI / 4),
        ([h[0], h[1], 0], [0, 0, 1], 2, 0.0),                         # edge
        ([h[0] - 0.05, h[1] - 0.05, h[2] + 0.1], [0, 0, -1], 3, PI / 2),  # near a corner
        ([h[0] + 0.6, 0, 0], [-1, 0, 0], 0, 0.0),                     # not touching
    ]
    if np.allclose(rotation, np.eye(3)):
        # exactly on a corner: three faces tie, the largest angle counts
        cases.append(([h[0], h[1], h[2]], [0, 0, -1], 3, PI / 2))
    tips = np.array([to_hand(c[0]) + position for c in cases])
    dirs = np.array([to_hand(c[1]) for c in cases])
    # evaluate one finger at a time: put the case on finger 0 and park the others far away
    far = np.asarray(position) + 100.0
    t3 = np.stack([np.stack([t, far, far + 5]) for t in tips])
    d3 = np.stack([np.stack([d, d, d]) for d in dirs])
    n = len(cases)
    boxes = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), box)
    out = ALL_TERMS(jnp.asarray(t3, jnp.float32), jnp.asarray(d3, jnp.float32), boxes,
                    jnp.full(n, r))
    np.testing.assert_allclose(out["contact_planes"], [c[2] for c in cases])
    np.testing.assert_allclose(out["raccoon_angle"], [c[3] for c in cases], atol=2e-3)


def test_contact_planes_cap_and_against_reference_areas():
    box = Box((1, 1, 1))
    tips = jnp.zeros((1, 3, 3))  # all at the centre; a radius-10 sphere touches all 6 faces
    out = ALL_TERMS(tips, jnp.zeros((1, 3, 3)), jax.tree.map(lambda x: x[None], box),
                    jnp.array([10.0]))
    assert float(out["contact_planes"][0]) == 9.0  # 3 per sphere (paper's maximum)
    # random: count of faces with positive (reference) area, away from tangency
    sizes, pos, rots, cents, radius = _feature_configs(120, 30)
    boxes = Box(sizes, pos, rots)
    fa = np.asarray(jax.jit(jax.vmap(face_areas))(boxes, jnp.asarray(cents, jnp.float32),
                                                  jnp.asarray(radius, jnp.float32)))
    geom = jax.jit(jax.vmap(lambda b, c, r: sphere_query(GraspContext(
        HAND, forward_kinematics(HAND, jnp.zeros((3, 3)))._replace(
            fingertips=jnp.broadcast_to(c, (3, 3))), b, FitnessParams(sphere_radius=r)))))(
        boxes, jnp.asarray(cents, jnp.float32), jnp.asarray(radius, jnp.float32))
    d = np.sqrt(np.concatenate([np.asarray(r) for r in geom.rect2], axis=-1)[:, 0])
    clear = np.all(np.abs(d - radius[:, None]) > 1e-3, axis=1)
    touched = d < radius[:, None]
    assert np.array_equal(touched[clear], (fa > 0)[clear])
    np.testing.assert_allclose(np.asarray(geom.sdf)[:, 0],
                               jax.vmap(signed_distance)(boxes, jnp.asarray(cents, jnp.float32)),
                               atol=1e-6)


# ----------------------------------------------------------------------------- segments


def test_segment_distance_against_reference():
    rng = np.random.default_rng(4)
    n = 400
    p1, q1, p2, q2 = (rng.normal(size=(n, 3)) for _ in range(4))
    # adversarial: parallel, collinear-overlapping, degenerate points, crossing
    k = n // 8
    q2[:k] = p2[:k] + (q1[:k] - p1[:k]) * rng.uniform(-2, 2, (k, 1))          # parallel
    p2[k:2 * k] = p1[k:2 * k] + 0.3 * (q1[k:2 * k] - p1[k:2 * k])             # collinear
    q2[k:2 * k] = p1[k:2 * k] + 1.7 * (q1[k:2 * k] - p1[k:2 * k])
    q1[2 * k:3 * k] = p1[2 * k:3 * k]                                          # point vs seg
    q2[3 * k:4 * k] = p2[3 * k:4 * k]                                          # seg vs point
    q1[4 * k:5 * k] = p1[4 * k:5 * k]                                          # point vs point
    q2[4 * k:5 * k] = p2[4 * k:5 * k]
    mid = 0.5 * (p1[5 * k:6 * k] + q1[5 * k:6 * k])                            # crossing
    p2[5 * k:6 * k] = mid - rng.normal(size=(k, 3))
    q2[5 * k:6 * k] = 2 * mid - p2[5 * k:6 * k]
    ref = np.array([segment_distance_ref(p1[i], q1[i], p2[i], q2[i]) for i in range(n)])
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    d2 = np.asarray(jax.jit(segment_distance2)(f32(p1), f32(q1), f32(p2), f32(q2)))
    got = np.sqrt(d2)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, ref, atol=2e-3)  # sqrt of float32 squared distance
    # squared distances near zero are accurate in absolute terms
    np.testing.assert_allclose(d2, ref**2, atol=2e-5, rtol=1e-4)
    # point-segment
    ps = np.sqrt(np.asarray(jax.jit(point_segment_distance2)(f32(p1), f32(p2), f32(q2))))
    ps_ref = np.array([segment_distance_ref(p1[i], p1[i], p2[i], q2[i]) for i in range(n)])
    np.testing.assert_allclose(ps, ps_ref, atol=2e-3)


def test_segment_hits_box_against_sampling():
    rng = np.random.default_rng(5)
    n = 300
    h = np.array([0.5, 1.0, 0.3])
    a = rng.uniform(-1.5, 1.5, (n, 3))
    b = rng.uniform(-1.5, 1.5, (n, 3))
    b[:20] = a[:20]  # points
    b[20:40, 1] = a[20:40, 1]  # parallel to a slab
    hits = jax.jit(segment_hits_box)
    got = np.asarray(hits(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32),
                          jnp.asarray(h, jnp.float32)))
    t = np.linspace(0, 1, 4001)[:, None, None]
    pts = a + t * (b - a)
    depth = np.min(h - np.abs(pts), axis=-1)   # > 0 inside
    best = depth.max(axis=0)
    clear = np.abs(best) > 1e-3
    assert np.array_equal(got[clear], (best > 0)[clear])
    # shrunk to nothing: never hit
    assert not np.any(np.asarray(hits(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32),
                                      jnp.asarray(h - 1.0, jnp.float32))))


# ----------------------------------------------------------------------------- rules



FAR_BOX = Box((1, 1, 1), (0, 0, 10.0))


@jax.jit
def _rules(q, box, params):
    return fit.feasibility(fit.make_context(HAND, q, box, params))


def _r(q, box=FAR_BOX, params=DEFAULT_PARAMS):
    """Feasibility and rules of one genome (the rules alone: a small program per box)."""
    feasible, reasons = _rules(jnp.asarray(q, jnp.float32), box, _traced(params))
    return bool(feasible), {k: bool(v) for k, v in reasons.items()}


def test_rules_hand_worked():
    d = np.deg2rad
    ok, reasons = _r(np.zeros((3, 3)))
    assert ok and all(reasons.values())
    # finger 1 yawed -90 deg and flexed: it swings across finger 2 (tip2.y > tip1.y)
    q = np.zeros((3, 3))
    q[0] = [-PI / 2, PI / 2, 0]
    ok, reasons = _r(q)
    assert not ok and not reasons["finger_order"]
    # fingers flexed forward past the (upright) thumb: tip x > thumb tip x
    q = np.zeros((3, 3))
    q[0, 1] = q[1, 1] = d(80)
    ok, reasons = _r(q)
    assert not reasons["thumb_opposition"] and reasons["finger_order"]
    # fingertips too close (separation requirement larger than their distance 1.5)
    ok, reasons = _r(np.zeros((3, 3)), params=DEFAULT_PARAMS._replace(min_tip_separation=1.6))
    assert not reasons["fingertip_separation"]
    ok, reasons = _r(np.zeros((3, 3)), params=DEFAULT_PARAMS._replace(min_tip_separation=1.4))
    assert reasons["fingertip_separation"]
    # finger 1 leaning into finger 2: capsules collide
    q = np.zeros((3, 3))
    q[0] = [-PI / 2, PI / 4, 0]
    ok, reasons = _r(q)
    assert not reasons["link_collision"]


def test_penetration_rules():
    q = np.zeros((3, 3))  # tips at z = 3.414, fingertip radius 0.375
    top = 3.414 + 0.375
    shallow = Box((6, 6, 1), (0, 0, top - 0.03 + 0.5))
    deep = Box((6, 6, 1), (0, 0, top - 0.2 + 0.5))
    swallowed = Box((6, 6, 1), (0, 0, 3.414))
    assert _r(q, shallow)[1]["fingertip_penetration"]
    assert not _r(q, deep)[1]["fingertip_penetration"]
    assert _r(q, deep)[1]["link_penetration"]
    assert not _r(q, swallowed)[1]["link_penetration"]
    assert not _r(q, swallowed)[1]["fingertip_penetration"]
    # a thin bar through finger 1's proximal link; tips stay clear
    bar = Box((1, 0.2, 0.2), (-1, 0.75, 1.0))
    ok, reasons = _r(q, bar)
    assert not reasons["link_penetration"] and reasons["fingertip_penetration"]
    # the axis runs through the bar (half width 0.1): the capsule sinks 0.3 + 0.1 = 0.4 in
    ok, reasons = _r(q, bar, DEFAULT_PARAMS._replace(max_link_depth=0.35))
    assert not reasons["link_penetration"]
    ok, reasons = _r(q, bar, DEFAULT_PARAMS._replace(max_link_depth=0.45))
    assert reasons["link_penetration"]


@pytest.mark.parametrize("sink, ok", [(0.02, True), (0.05, False)])
def test_link_capsule_depth(sink, ok):
    # finger 1 points straight up along x = -1, y = 0.75; a wall beside its proximal link
    q = np.zeros((3, 3))
    wall_x = -1.0 + 0.3 - sink  # the capsule surface (radius 0.3) sinks `sink` into the wall
    wall = Box((1.0, 0.4, 1.0), (wall_x + 0.5, 0.75, 1.0))
    assert bool(_r(q, wall)[1]["link_penetration"]) == ok


def test_segment_box_distance_against_brute_force():
    rng = np.random.default_rng(0)
    h = np.array([0.5, 1.0, 0.3])
    a, b = rng.uniform(-2, 2, (500, 3)), rng.uniform(-2, 2, (500, 3))
    b[:20] = a[:20]  # degenerate segments are points
    got = np.asarray(jax.jit(fit.segment_box_distance)(a, b, h))
    t = np.linspace(0, 1, 20001)[:, None, None]
    p = a[None] + t * (b - a)[None]
    d = np.abs(p) - h
    ref = (np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)).min(0)
    np.testing.assert_allclose(got, ref, atol=2e-4)  # the reference's sampling step 1e-4


def test_feasibility_rule_selection():
    @jax.jit
    def run(q, box):
        ctx = fit.make_context(HAND, q, box)
        return fit.feasibility(ctx, rules=["link_collision"],
                               extra_rules={"never": lambda c: False})

    feasible, reasons = run(jnp.zeros((3, 3)), Box((1, 1, 1)))
    assert set(reasons) == {"link_collision", "never"} and not bool(feasible)
    ctx = GraspContext(HAND, None, None, FitnessParams())
    with pytest.raises(ValueError, match="valid rules"):
        fit.feasibility(ctx, rules=["nope"])


def test_collision_pairs_static():
    seg, tip_seg, tip_tip = rules.collision_pairs(3, 3, rules.static_link_lengths(HAND))
    assert len(seg) == 12 and len(tip_seg) == 12 and len(tip_tip) == 3
    seg, tip_seg, tip_tip = rules.collision_pairs(3, 3, None)  # traced hand: all links
    assert len(seg) == 27 + 3 and len(tip_seg) == 18


# ----------------------------------------------------------------------------- robustness


def _adversarial_boxes():
    """Boxes placed so that fingertips sit exactly on faces, edges and corners."""
    tips = np.asarray(forward_kinematics(HAND, jnp.zeros((3, 3))).fingertips)
    t = tips[0]
    boxes = [
        Box((2, 2, 2), t - [1, 0, 0]),             # tip on the +x face centre
        Box((2, 2, 2), t - [1, 1, 0]),             # on an edge
        Box((2, 2, 2), t - [1, 1, 1]),             # on a corner
        Box((2, 2, 2), t),                         # tip at the centre
        Box((1e-3, 1e-3, 1e-3), t),                # tiny box
        Box((1e3, 1e3, 1e3), (0, 0, 0)),           # huge box swallowing the hand
        Box((4, 4, 1), (0, 0, 3.414), random_rotations(1, 9)[0]),
    ]
    return boxes


def test_never_nan_random_and_adversarial_genomes():
    lo, hi = np.asarray(HAND.lower), np.asarray(HAND.upper)
    rng = np.random.default_rng(6)
    qs = [rng.uniform(lo, hi, (200, 3, 3))]
    corners = np.array([[lo[0, k] if (i >> k) & 1 else hi[0, k] for k in range(3)]
                        for i in range(8)])
    qs.append(np.stack([np.stack([corners[i], corners[j], corners[(i + j) % 8]])
                        for i in range(8) for j in range(8)]))
    qs.append(np.zeros((1, 3, 3)))
    q = np.concatenate(qs)
    assert q.shape[0] <= EVAL_PAD
    for box in _adversarial_boxes():
        terms, feasible, reasons = EVAL(q, box)
        for name, v in terms.items():
            assert np.all(np.isfinite(np.asarray(v))), (name, box)
        assert feasible.dtype == jnp.bool_
    # the "tip on a face centre" box: finger 0's sphere sees pi R^2 exactly (plus others)
    box = _adversarial_boxes()[0]
    kin = forward_kinematics(HAND, jnp.zeros((3, 3)))
    np.testing.assert_allclose(SA(box, kin.fingertips[:1], 0.5)[0], PI * 0.25, rtol=1e-5)


# terms whose float32 result depends on the evaluation order more than 1e-5: the squeeze
# model solves a 6 x 6 system whose condition number reaches 1e4-1e6 for near-singular fingers
TERM_RTOL = {"squeeze_rotation": 2e-3}


@pytest.mark.parametrize("name", sorted(fit.TERMS))
def test_terms_jit_vmap_equal_plain(name):
    sizes, pos, rots, cents, radius = _feature_configs(6, 40)
    rng = np.random.default_rng(7)
    dirs = rng.normal(size=(6, 3, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    tips = cents[:, None] + rng.normal(size=(6, 3, 3)) * 0.3
    tips, dirs = jnp.asarray(tips, jnp.float32), jnp.asarray(dirs, jnp.float32)
    boxes = Box(sizes, pos, rots)
    batched = ALL_TERMS(tips, dirs, boxes, jnp.asarray(radius, jnp.float32))[name]
    fn = fit.TERMS[name]
    tol, lazy_tol = TERM_RTOL.get(name, 1e-5), TERM_RTOL.get(name, 1e-6)
    for i in range(2):  # plain calls against the vmapped, jitted batch
        box = jax.tree.map(lambda x, i=i: x[i], boxes)
        params = FitnessParams(sphere_radius=float(radius[i]))
        plain = fn(_ctx(tips[i], dirs[i], box, params))
        np.testing.assert_allclose(plain, batched[i], rtol=tol, atol=tol)
    # the last one also jitted alone, and with its tip geometry computed lazily
    lazy = fn(_ctx(tips[i], dirs[i], box, params, with_geom=False))
    jitted = jax.jit(lambda t, d, b, p=params: fn(_ctx(t, d, b, p)))(tips[i], dirs[i], box)
    np.testing.assert_allclose(plain, lazy, rtol=lazy_tol, atol=lazy_tol)
    np.testing.assert_allclose(plain, jitted, rtol=tol, atol=tol)


def test_weights_resolution():
    w, terms = fit.resolve_terms(None, None)
    assert w == fit.DEFAULT_WEIGHTS and w["angle_spread"] == -1.0
    with pytest.raises(ValueError, match="valid names"):
        fit.resolve_terms({"nope": 1.0})
    w, terms = fit.resolve_terms({"sphere_area": 2.0}, {"mine": lambda c: 1.0})
    assert w == {"sphere_area": 2.0, "mine": 1.0}
    evaluate = lambda q, box: fit.evaluate(q, HAND, box, weights={"sphere_area": 2.0},
                                           extra_terms={"mine": lambda c: 1.0})
    box = Box((2.0, 1.0, 1.0), (0, 0, 3.6))  # the fingertips (z = 3.41) touch its bottom face
    def total_and_area(q, box):  # XLA drops the terms it does not return: a fast compile
        total, _, components = evaluate(q, box)
        return total, components["sphere_area"]

    total, area = jax.jit(total_and_area)(jnp.zeros((3, 3)), box)
    assert float(area) > 0.1
    np.testing.assert_allclose(total, 2 * area + 1.0, rtol=1e-6)
    _, _, comps = jax.eval_shape(evaluate, jnp.zeros((3, 3)), box)
    assert set(comps) == set(fit.TERMS) | {"mine"}


def test_segment_box_gap2_against_brute_force():
    rng = np.random.default_rng(1)
    h = np.array([0.5, 1.0, 0.3])
    a, b = rng.uniform(-2, 2, (800, 3)), rng.uniform(-2, 2, (800, 3))
    b[:20] = a[:20]  # points
    b[20:60] = a[20:60]
    b[20:60, rng.integers(0, 3, 40)] += 1.0  # parallel to an axis
    got = np.asarray(jax.jit(fit.segment_box_gap2)(a.astype(np.float32),
                                                   b.astype(np.float32), h))
    # jit == plain call, up to float32 rounding (XLA contracts into FMAs under jit)
    np.testing.assert_allclose(got, np.asarray(fit.segment_box_gap2(a, b, h)),
                               rtol=1e-5, atol=1e-6)
    t = np.linspace(0, 1, 20001)[:, None, None]
    ref = np.full(len(a), np.inf)
    for chunk in np.array_split(np.arange(len(t)), 20):
        p = a[None] + t[chunk] * (b - a)[None]
        e = p - np.clip(p, -h, h)
        ref = np.minimum(ref, np.sum(e * e, -1).min(0))
    # exact (float32) against a 1e-4-step sampling: the sampled minimum is an upper bound
    assert np.all(np.sqrt(got) <= np.sqrt(ref) + 1e-5)
    np.testing.assert_allclose(np.sqrt(got), np.sqrt(ref), atol=2e-4)
    touching = ref == 0.0
    assert touching.any() and np.all(got[touching] == 0.0)


@pytest.mark.parametrize("depth", [1.0 / 32.0, 0.1, 0.29])
def test_link_penetration_exact_matches_signed_search(depth):
    """The exact gap test (need > 0) and the signed golden-section test agree on random
    grasps near the long box, except within the search's 1e-4 tolerance of the limit."""
    from jaxgrasp.problem import GraspProblem

    box = Box((1.0, 1.0, 6.0), (0.0, 0.0, 3.75))
    params = DEFAULT_PARAMS._replace(max_link_depth=depth)
    pb = GraspProblem(params=params)
    q = jax.random.uniform(jax.random.key(3), (4000, 3, 3), minval=pb.lower, maxval=pb.upper)

    exact = jax.vmap(lambda q: rules.rule_link_penetration(
        fit.make_context(HAND, q, box, params)))(q)
    # the signed reference: traced parameters force the golden-section path
    signed = jax.vmap(lambda q, d: rules.rule_link_penetration(
        fit.make_context(HAND, q, box, params._replace(max_link_depth=d))),
        in_axes=(0, None))(q, jnp.float32(depth))
    exact, signed = np.asarray(exact), np.asarray(signed)
    assert 0 < exact.sum() < len(exact)
    assert np.mean(exact != signed) < 2e-3


def test_context_is_plain_data_a_tree_map_keeps_every_term():
    """Everything terms share is a field of the context: a ``tree_map`` copy (which drops any
    attribute a pytree node does not flatten) gives the same values, jitted as one program."""
    box = Box((1.0, 1.0, 6.0), (0.0, 0.0, 3.75))
    q = jnp.array([[0.15, -0.47, 2.02], [0.0, -0.63, 2.2], [1.31, -0.45, 1.97]])
    params = FitnessParams(thick_box=True)

    @jax.jit
    def both(q, box):
        ctx = fit.make_context(HAND, q, box, params)
        copy = jax.tree.map(lambda x: x, ctx)
        names = [n for n in fit.TERMS if n not in ("epsilon", "squeeze_rotation")]
        return ({n: fit.TERMS[n](ctx) for n in names}, {n: fit.TERMS[n](copy) for n in names},
                fit.feasibility(ctx)[1], fit.feasibility(copy)[1])

    a, b, ra, rb = both(q, box)
    for name in a:
        assert float(a[name]) == float(b[name]), name
    assert {k: bool(v) for k, v in ra.items()} == {k: bool(v) for k, v in rb.items()}
    assert isinstance(fit.make_context(HAND, q, box).box, Box)  # the old field name reads


# ----------------------------------------------------------------------------- N fingers


def _polygon_ref(points):
    """Float64 reference of terms.fingertip_polygon: (area, interior angles, sorted)."""
    p = np.asarray(points, np.float64)
    d = p - p.mean(0)
    _, vecs = np.linalg.eigh(d.T @ d)
    n = vecs[:, 0]
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    uv = np.stack([d @ e1, d @ e2], 1)
    uv = uv[np.argsort(np.arctan2(uv[:, 1], uv[:, 0]))]
    if np.sum(uv[:, 0] * np.roll(uv[:, 1], -1) - np.roll(uv[:, 0], -1) * uv[:, 1]) < 0:
        uv = uv[::-1]  # the reference's basis may be left-handed
    nxt, prv = np.roll(uv, -1, 0) - uv, np.roll(uv, 1, 0) - uv
    area = 0.5 * np.sum(uv[:, 0] * np.roll(uv[:, 1], -1) - np.roll(uv[:, 0], -1) * uv[:, 1])
    ang = np.mod(np.arctan2(nxt[:, 0] * prv[:, 1] - nxt[:, 1] * prv[:, 0],
                            np.sum(nxt * prv, 1)), 2 * PI)
    return area, np.sort(ang)


def _points_hand(points):
    """A hand of N one-joint fingers whose fingertips sit at ``points`` (q = 0)."""
    from jaxgrasp.hands import make_hand

    n = len(points)
    return make_hand(base_positions=points, base_rotations=[np.eye(3)] * n,
                     joint_axes=[[[0.0, 0.0, 1.0]]] * n, joint_offsets=np.zeros((n, 1, 3)),
                     tip_offset=np.zeros((n, 3)), lower=np.zeros((n, 1)),
                     upper=np.zeros((n, 1)), link_radius=0.1, fingertip_radius=0.2)


def test_fingertip_polygon_against_float64_reference():
    from jaxgrasp.terms import fingertip_polygon

    poly = jax.jit(fingertip_polygon)
    rng = np.random.default_rng(0)
    for n in (4, 5, 6):
        r = 2.0
        ring = np.array([[r * np.cos(a), r * np.sin(a), 0.0]
                         for a in 2 * PI * np.arange(n) / n])
        for rot in random_rotations(3, seed=n):
            pts = rng.permutation(ring) @ rot.T + rng.normal(size=3)
            area, ang = poly(jnp.asarray(pts, jnp.float32))
            np.testing.assert_allclose(area, 0.5 * n * r * r * np.sin(2 * PI / n), rtol=1e-5)
            np.testing.assert_allclose(ang, (n - 2) * PI / n, atol=1e-4)
        for _ in range(5):  # random, roughly planar, star-shaped
            pts = rng.normal(size=(n, 3)) * [2.0, 1.5, 0.2]
            area, ang = poly(jnp.asarray(pts, jnp.float32))
            ref_area, ref_ang = _polygon_ref(pts)
            np.testing.assert_allclose(area, ref_area, rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(np.sort(np.asarray(ang)), ref_ang, atol=1e-3)
            np.testing.assert_allclose(np.sum(ang), (n - 2) * PI, atol=1e-4)


def test_polygon_terms_for_n_fingers():
    from jaxgrasp import terms

    square = [[0, 0, 1], [2, 0, 1], [2, 2, 1], [0, 2, 1]]
    pentagon = [[np.cos(a), np.sin(a), 3.0] for a in 2 * PI * np.arange(5) / 5]
    box = Box(size=(1.0, 1.0, 1.0), position=(0.0, 0.0, -20.0))  # far: no sphere touches
    for pts, area, spread in ((square, 4.0, 0.0), (pentagon, 2.5 * np.sin(2 * PI / 5), 0.0),
                              ([[0, 0, 0], [1, 0, 0], [3, 0, 0], [1, 1, 0]], 1.5, None)):
        hand = _points_hand(pts)
        kin = forward_kinematics(hand, jnp.zeros(hand.lower.shape))
        ctx = GraspContext(hand, kin, box, FitnessParams(contact_gate=False))
        np.testing.assert_allclose(terms.triangle_area(ctx), area, rtol=1e-5)
        s = float(terms.angle_spread(ctx))
        if spread is not None:
            np.testing.assert_allclose(s, spread, atol=1e-5)
        else:  # a reflex vertex: angles 90-deg... reference
            _, ang = _polygon_ref(pts)
            n = len(pts)
            np.testing.assert_allclose(s, np.sqrt(np.mean((ang - (n - 2) * PI / n) ** 2)),
                                       atol=1e-4)
        gated = GraspContext(hand, kin, box, FitnessParams())
        assert float(terms.triangle_area(gated)) == 0.0
        np.testing.assert_allclose(terms.angle_spread(gated),
                                   terms.worst_angle_spread(len(pts)), rtol=1e-6)
        # finger_roles forces the paper's triangle of three fingertips
        tri = GraspContext(hand, kin, box, FitnessParams(contact_gate=False,
                                                         finger_roles=(0, 1, 2)))
        a, b, c = (np.asarray(pts[i], float) for i in range(3))
        np.testing.assert_allclose(terms.triangle_area(tri),
                                   0.5 * np.linalg.norm(np.cross(b - a, c - a)), rtol=1e-5)
    assert math.isclose(terms.worst_angle_spread(3), terms.WORST_ANGLE_SPREAD)


def test_collision_pairs_excluded_and_point_links():
    # a finger of links 0 (length 1), 1 (a point), 2 (length 1): links 0 and 2 meet at the
    # point link and count as adjacent; an excluded pair is dropped
    lengths = np.array([[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    seg, tip_seg, _ = rules.collision_pairs(2, 3, lengths)
    assert (0, 2) not in seg and (3, 5) in seg
    seg_x, tip_x, _ = rules.collision_pairs(2, 3, lengths, excluded=frozenset({(0, 3), (2, 5)}))
    assert (0, 3) not in seg_x and set(seg) - set(seg_x) == {(0, 3), (2, 5)}
    assert (0, 5) not in tip_x and (1, 2) not in tip_x and (0, 4) in tip_x
