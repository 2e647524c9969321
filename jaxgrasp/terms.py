"""The fitness terms: one pure function ``term(ctx: GraspContext) -> scalar`` per component.

The paper's components (Fernandez & Walker, s. 4) and literature and physics-derived terms
that are weighted 0 unless asked for.  Terms read the hand, its kinematics and the virtual
spheres' query through the object interface (:mod:`jaxgrasp.objects`), never the shape of the
object itself.  Units: inches, square inches, radians, counts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from jaxgrasp import metrics, tracing
from jaxgrasp.geometry import atan2, atan2_nonneg, dot_c, pseudo_angle
from jaxgrasp.kinematics import parts_of

if TYPE_CHECKING:
    from jaxgrasp.fitness import GraspContext

__all__ = [
    "sphere_area_term",
    "triangle_area",
    "angle_spread",
    "contact_planes",
    "raccoon_angle",
    "epsilon",
    "grasp_isotropy",
    "face_margin",
    "squeeze_rotation",
    "all_spheres_touch",
    "triangle_fingers",
    "fingertip_polygon",
    "worst_angle_spread",
    "WORST_ANGLE_SPREAD",
    "TERMS",
    "DEFAULT_WEIGHTS",
]

#: Angle spread of a degenerate triangle (angles ``(0, 0, pi)``), rad.
WORST_ANGLE_SPREAD = math.pi * math.sqrt(2.0) / 3.0


def worst_angle_spread(n: int) -> float:
    """Angle spread of a collinear ``n``-gon (angles ``0, 0`` at its ends and ``pi`` at the
    ``n - 2`` others) about ``(n - 2) pi / n``: ``pi sqrt(2 (n - 2)) / n`` rad
    (:data:`WORST_ANGLE_SPREAD` for ``n = 3``)."""
    return math.pi * math.sqrt(2.0 * (n - 2)) / n


# ----------------------------------------------------------------------------- shared reads


def kin_parts(ctx: GraspContext):
    """The context's kinematics in component form (its ``parts``, or slices of ``kin``)."""
    return ctx.parts if ctx.parts is not None else parts_of(ctx.kin)


def sphere_query(ctx: GraspContext):
    """The object's query of the virtual spheres (``ctx.geom``, or computed now)."""
    if ctx.geom is not None:
        return ctx.geom
    p = kin_parts(ctx)
    return ctx.obj.sphere_query(p.tips, p.dirs, ctx.params.sphere_radius)


def _reach2(ctx: GraspContext, query) -> jax.Array:
    """``[F]`` squared contact reach ``max(R - contact_depth, 0)^2`` of each virtual sphere."""
    return jnp.square(jnp.maximum(query.radius - ctx.params.contact_depth, 0.0))


def all_spheres_touch(ctx: GraspContext) -> jax.Array:
    """True when every virtual sphere touches the object (reaches ``contact_depth`` into its
    surface; bool scalar)."""
    q = sphere_query(ctx)
    return jnp.all(ctx.obj.query_surface_distance2(q) < _reach2(ctx, q))


def triangle_fingers(ctx: GraspContext) -> tuple[int, int, int] | None:
    """The fingertips ``(a, b, c)`` of the triangle terms: ``params.finger_roles`` when given,
    else the hand's declared ``(finger 1, finger 2, thumb)``, else fingertips ``(0, 1, 2)``;
    ``None`` for a hand of fewer than three fingers."""
    if ctx.params.finger_roles is not None:
        return tuple(ctx.params.finger_roles)
    declared = ctx.hand.roles.triangle
    if declared is not None:
        return declared
    return (0, 1, 2) if ctx.hand.num_fingers >= 3 else None


def _triangle(ctx: GraspContext):
    """``(2 S, AB, AC, BC)`` of the fingertip triangle (component form), or ``None``."""
    fingers = triangle_fingers(ctx)
    if fingers is None:
        return None
    f1, f2, th = fingers
    t = kin_parts(ctx).tips
    a, b, c = (tuple(v[..., i] for v in t) for i in (f1, f2, th))
    ab = tuple(v - u for u, v in zip(a, b, strict=True))
    ac = tuple(v - u for u, v in zip(a, c, strict=True))
    bc = tuple(v - u for u, v in zip(b, c, strict=True))
    cr = (ab[1] * ac[2] - ab[2] * ac[1], ab[2] * ac[0] - ab[0] * ac[2],
          ab[0] * ac[1] - ab[1] * ac[0])
    two_s = jnp.sqrt(dot_c(cr, cr))  # 2 * area; sqrt(0) = 0 is value-safe
    return two_s, ab, ac, bc


def _plane_normal(c):
    """Unit eigenvector (3-tuple) of the smallest eigenvalue of the symmetric ``3 x 3``
    matrix ``c`` (nested lists of scalars, read ``c[i][k]`` for ``i <= k``; closed form:
    Smith's trigonometric eigenvalue, then the largest cross product of two rows of
    ``c - lambda I``, the first on ties); ``+z`` when ``c`` has no preferred direction."""
    c00, c01, c02, c11, c12, c22 = c[0][0], c[0][1], c[0][2], c[1][1], c[1][2], c[2][2]
    q = (c00 + c11 + c22) / 3.0
    off = c01 * c01 + c02 * c02 + c12 * c12
    p2 = jnp.square(c00 - q) + jnp.square(c11 - q) + jnp.square(c22 - q) + 2.0 * off
    p = jnp.sqrt(p2 / 6.0)
    inv_p = 1.0 / jnp.where(p > 0.0, p, 1.0)
    b00, b11, b22 = (c00 - q) * inv_p, (c11 - q) * inv_p, (c22 - q) * inv_p
    b01, b02, b12 = c01 * inv_p, c02 * inv_p, c12 * inv_p
    det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
           + b02 * (b01 * b12 - b11 * b02))
    phi = jnp.arccos(jnp.clip(det / 2.0, -1.0, 1.0)) / 3.0
    lam = q + 2.0 * p * jnp.cos(phi + 2.0 * math.pi / 3.0)
    m = ((c00 - lam, c01, c02), (c01, c11 - lam, c12), (c02, c12, c22 - lam))
    cross = lambda x, y: (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2],  # noqa: E731
                          x[0] * y[1] - x[1] * y[0])
    cands = (cross(m[0], m[1]), cross(m[0], m[2]), cross(m[1], m[2]))
    n2 = [dot_c(v, v) for v in cands]
    first = (n2[0] >= n2[1]) & (n2[0] >= n2[2])
    second = n2[1] >= n2[2]
    best = tuple(jnp.where(first, x, jnp.where(second, y, z)) for x, y, z in zip(*cands))
    norm2 = jnp.where(first, n2[0], jnp.where(second, n2[1], n2[2]))
    ok = norm2 > 1e-30
    inv = 1.0 / jnp.sqrt(jnp.where(ok, norm2, 1.0))
    return (jnp.where(ok, best[0] * inv, 0.0), jnp.where(ok, best[1] * inv, 0.0),
            jnp.where(ok, best[2] * inv, 1.0))


def _sort_by(key, *payload):
    """Lists of ``N`` arrays sorted by ``key`` (ascending, stable: as ``argsort``), by an
    odd-even transposition network of compare-exchanges: a few selects per pair instead of
    a sort, which vmaps into elementwise operations (each round stored, not fused into the
    next: XLA:CPU would recompute the whole network per output)."""
    key, payload = list(key), [list(v) for v in payload]
    n = len(key)
    for r in range(n):
        for i in range(r % 2, n - 1, 2):
            swap = key[i] > key[i + 1]
            for v in [key, *payload]:
                v[i], v[i + 1] = (jnp.where(swap, v[i + 1], v[i]),
                                  jnp.where(swap, v[i], v[i + 1]))
        key, *payload = tracing.barrier((key, *payload))  # a round's selects stored once
    return key, *payload


def fingertip_polygon(points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Area and interior angles of the polygon of ``points [N, 3]`` (in) in their plane.

    The plane: through the centroid, normal to the direction of least variance (the smallest
    eigenvector of the points' 3 x 3 covariance).  The points, projected into it, are ordered
    by their angle about the centroid (a star-shaped, simple polygon); the area is the
    shoelace sum of the ordered points (in^2) and the interior angle at each vertex the angle
    from its next to its previous edge, in ``[0, 2 pi)`` (rad; they sum to ``(N - 2) pi``).
    Coincident points give an angle of 0.  Returns ``(area [], angles [N])``.
    """
    return _polygon_c(tuple(points[..., c] for c in range(3)))


def _polygon_c(t):
    """:func:`fingertip_polygon` of the points ``t`` (3-tuple of ``[..., N]``)."""
    n = t[0].shape[-1]
    pts = [tuple(x[..., i] for x in t) for i in range(n)]
    centre = tuple(sum(p[c] for p in pts) / n for c in range(3))
    d = [tuple(p[c] - centre[c] for c in range(3)) for p in pts]
    cov = [[sum(v[i] * v[k] for v in d) / n if k >= i else None for k in range(3)]
           for i in range(3)]
    nx, ny, nz = _plane_normal(cov)
    # an orthonormal in-plane basis (Duff et al. 2017)
    sign = jnp.where(nz >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + nz)
    bb = nx * ny * a
    e1 = (1.0 + sign * nx * nx * a, sign * bb, -sign * nx)
    e2 = (bb, sign + ny * ny * a, -ny)
    u = [dot_c(v, e1) for v in d]
    v = [dot_c(w, e2) for w in d]
    # sorted by a pseudo-angle (the order of atan2, no transcendental), stored once
    keys = tracing.store_once([pseudo_angle(y, x) for x, y in zip(u, v)], u[0])
    _, u, v = _sort_by(keys, u, v)
    u, v = jnp.stack(u, -1), jnp.stack(v, -1)
    un, vn = jnp.roll(u, -1, -1), jnp.roll(v, -1, -1)
    up, vp = jnp.roll(u, 1, -1), jnp.roll(v, 1, -1)
    area = 0.5 * jnp.sum(u * vn - un * v, -1)
    ex, ey, px, py = un - u, vn - v, up - u, vp - v
    angle = atan2(ex * py - ey * px, ex * px + ey * py)
    angle = jnp.where(angle < 0.0, angle + 2.0 * math.pi, angle)
    return jnp.maximum(area, 0.0), angle


def _polygon(ctx: GraspContext):
    """``(area, angles)`` of :func:`fingertip_polygon` over all fingertips for a hand of more
    than three fingers (and no ``params.finger_roles``), else ``None`` (the triangle)."""
    if ctx.params.finger_roles is not None or ctx.hand.num_fingers <= 3:
        return None
    # the tips and the polygon stored once: two terms read it
    return tracing.barrier(_polygon_c(tracing.barrier(kin_parts(ctx).tips)))


# ----------------------------------------------------------------------------- the paper's


def sphere_area_term(ctx: GraspContext) -> jax.Array:
    """Virtual spheres (paper 4.1): total object surface area inside the fingertip spheres.

    ``sum_f area(surface ∩ sphere(tip_f, R_f))``, in^2 (one sphere per finger, centred on the
    fingertip centre, radius ``params.sphere_radius``).  ``params.thick_box`` lets the object
    use a cheaper exact form (:meth:`jaxgrasp.objects.Box.query_sphere_area`).  Maximise.
    """
    return ctx.obj.query_sphere_area(sphere_query(ctx), ctx.params.sphere_radius,
                                     ctx.params.thick_box)


def triangle_area(ctx: GraspContext) -> jax.Array:
    """Triangle area (paper 4.2): ``|(b - a) × (c - a)| / 2`` of three fingertips, in^2.

    The vertices are the fingertips of :func:`triangle_fingers` (0 for a hand of fewer than
    three fingers).  A hand of ``N > 3`` fingers (without ``params.finger_roles``) uses the
    polygon of all its fingertips in their best-fit plane (:func:`fingertip_polygon`).  With
    ``params.contact_gate`` it is 0 unless every virtual sphere touches the object.  Maximise.
    """
    poly = _polygon(ctx)
    if poly is not None:
        counts = ~jnp.asarray(ctx.params.contact_gate, bool) | all_spheres_touch(ctx)
        return jnp.where(counts, poly[0], 0.0)
    tri = _triangle(ctx)
    if tri is None:
        return jnp.zeros((), ctx.kin.fingertips.dtype)
    two_s, _, _, _ = tri
    counts = ~jnp.asarray(ctx.params.contact_gate, bool) | all_spheres_touch(ctx)
    return jnp.where(counts, 0.5 * two_s, 0.0)


def angle_spread(ctx: GraspContext) -> jax.Array:
    """Triangle angles (paper 4.3): population std of the fingertip triangle's angles, rad.

    Angles via ``atan2(|AB × AC|, AB · AC)`` (the cross norm is the same ``2 S`` at every
    vertex): ``alpha = atan2(2S, AB·AC)``, ``beta = atan2(2S, -AB·BC)``,
    ``gamma = pi - alpha - beta``; ``std = sqrt(mean((theta - pi/3)^2))``.  Equilateral -> 0.
    Degenerate triangles (collinear or coincident tips) give angles ``(0, 0, pi)``, the
    largest spread ``pi sqrt(2)/3``, as does a grasp with ``params.contact_gate`` whose
    spheres do not all touch the object, or a hand of fewer than three fingers.  A hand of
    ``N > 3`` fingers (without ``params.finger_roles``) uses the interior angles of its
    fingertip polygon (:func:`fingertip_polygon`) about the regular polygon's
    ``(N - 2) pi / N``; its worst value is the collinear polygon's
    (:func:`worst_angle_spread`).  Minimise (default weight -1).
    """
    poly = _polygon(ctx)
    if poly is not None:
        n = ctx.hand.num_fingers
        mean = (n - 2) * math.pi / n
        spread = jnp.sqrt(jnp.maximum(jnp.mean(jnp.square(poly[1] - mean)), 0.0))
        counts = ~jnp.asarray(ctx.params.contact_gate, bool) | all_spheres_touch(ctx)
        return jnp.where(counts, spread, worst_angle_spread(n))
    tri = _triangle(ctx)
    if tri is None:
        return jnp.full((), WORST_ANGLE_SPREAD, ctx.kin.fingertips.dtype)
    two_s, ab, ac, bc = tri
    alpha = jnp.arctan2(two_s, dot_c(ab, ac))
    beta = jnp.arctan2(two_s, -dot_c(ab, bc))
    gamma = math.pi - alpha - beta
    third = math.pi / 3.0
    var = (jnp.square(alpha - third) + jnp.square(beta - third) + jnp.square(gamma - third)) / 3.0
    spread = jnp.sqrt(jnp.maximum(var, 0.0))
    counts = ~jnp.asarray(ctx.params.contact_gate, bool) | all_spheres_touch(ctx)
    return jnp.where(counts, spread, WORST_ANGLE_SPREAD)


def contact_planes(ctx: GraspContext) -> jax.Array:
    """Multiple object planes (paper 4.4): number of surface planes the virtual spheres touch.

    A plane is touched when the sphere reaches ``params.contact_depth`` past it (for a box:
    the distance from the centre to the face *rectangle* is below ``R - contact_depth``; with
    depth 0 a positive disc ∩ face area).  Per sphere the count is capped at
    ``params.max_planes_per_sphere`` (3); summed over fingers (maximum 9 for three fingers).
    Count (float).  Maximise.
    """
    q = sphere_query(ctx)
    count = ctx.obj.query_planes_within(q, _reach2(ctx, q))
    return jnp.sum(jnp.minimum(count, ctx.params.max_planes_per_sphere))


def raccoon_angle(ctx: GraspContext) -> jax.Array:
    """Raccoon grasping (paper 4.5): angle between each distal link and the surface it touches.

    The surface a finger touches and its normal ``n`` come from the object
    (:meth:`~jaxgrasp.objects.Box.query_normal_split`; a box: the face nearest the fingertip
    centre).  The angle between the distal direction ``u`` and that surface is
    ``asin(|u · n|)`` in ``[0, pi/2]`` (``pi/2`` = perpendicular to the surface), computed as
    the well-conditioned ``atan2(|u · n|, |u - (u · n) n|)``.  Fingers whose virtual sphere
    touches no surface contribute 0.  Sum over fingers, rad (maximum ``F pi/2``).  Maximise.
    """
    q = sphere_query(ctx)
    un2, ut2 = ctx.obj.query_normal_split(q)
    angle = atan2_nonneg(jnp.sqrt(un2), jnp.sqrt(ut2))                      # = asin(|u . n|)
    touching = ctx.obj.query_surface_distance2(q) < _reach2(ctx, q)
    return jnp.sum(jnp.where(touching, angle, 0.0))


# ----------------------------------------------------------------------------- literature


def epsilon(ctx: GraspContext) -> jax.Array:
    """Signed Ferrari-Canny Q1 of the fingertip contacts (dimensionless; maximise):
    :func:`jaxgrasp.metrics.epsilon_from_context`."""
    return metrics.epsilon_from_context(ctx)


def grasp_isotropy(ctx: GraspContext) -> jax.Array:
    """Least singular value of the fingertip grasp matrix (dimensionless; maximise):
    :func:`jaxgrasp.metrics.isotropy_from_context`."""
    return metrics.isotropy_from_context(ctx)


def face_margin(ctx: GraspContext) -> jax.Array:
    """Face contact: how far inside its facet each touching fingertip's contact point lies.

    ``sum_f min(margin_f, metrics.FACE_MARGIN_CAP)`` over the fingertips that touch the object
    (:meth:`~jaxgrasp.objects.Box.contact_margin`: for a box the distance of the closest box
    point to the boundary of the fingertip's face; 0 on an edge or corner), in; at most
    ``F * FACE_MARGIN_CAP``.  Maximise: fingertips on edges and corners roll off as soon as the
    hold test squeezes.
    """
    return metrics.face_margin_from_context(ctx)


def squeeze_rotation(ctx: GraspContext) -> jax.Array:
    """Squeeze balance: the object rotation the hold test's squeeze is predicted to cause.

    Linear compliance model of :func:`jaxgrasp.metrics.squeeze_response` (position-servo
    fingers pushing ``metrics.SQUEEZE_DEPTH_IN`` into the object along the contact normals;
    the free object settles where the fingertip forces balance), rad in
    ``[0, metrics.SQUEEZE_MAX_ROTATION]``; 0 when no fingertip touches.  Minimise (give it
    a negative weight): the hold test fails at 15 degrees.
    """
    return metrics.squeeze_rotation_from_context(ctx)


TERMS: dict[str, Callable[[GraspContext], jax.Array]] = {
    "sphere_area": sphere_area_term,
    "triangle_area": triangle_area,
    "angle_spread": angle_spread,
    "contact_planes": contact_planes,
    "raccoon_angle": raccoon_angle,
    # literature metrics, weight 0 unless asked for
    "epsilon": epsilon,
    "grasp_isotropy": grasp_isotropy,
    # physics-derived terms, weight 0 unless asked for (docs/physics.md, "Why grasps fail")
    "face_margin": face_margin,
    "squeeze_rotation": squeeze_rotation,
}

#: The paper's plain sum, with the angle spread negated so that a small spread is rewarded.
DEFAULT_WEIGHTS: dict[str, float] = {
    "sphere_area": 1.0,
    "triangle_area": 1.0,
    "angle_spread": -1.0,
    "contact_planes": 1.0,
    "raccoon_angle": 1.0,
}
