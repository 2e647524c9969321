"""The paper's grasp fitness, one pure JAX function per component (Fernandez & Walker, s. 4-5).

Every term is a function ``term(ctx: GraspContext) -> scalar`` so that a user can weight,
drop or replace it, or add a new one, without editing the library.  The total is the plain
weighted sum ``sum_k w_k * term_k(ctx)`` (paper section 5 adds inches^2, radians and counts;
:data:`DEFAULT_WEIGHTS` reproduces it with the angle-spread term negated so that a small
spread is rewarded).  Feasibility (paper 4.6: "configurations with an intersection are
deleted") is reported separately by :func:`feasibility`.

Units: inches, square inches, radians, counts.  Everything is float32 friendly, jit/vmap
friendly, branch-free and never NaN for finite inputs (degenerate triangles, coincident
points, centres exactly on faces/edges/corners included).

Shared geometry: :func:`make_context` runs the forward kinematics once and computes the
fingertip geometry in the box frame once (:class:`TipGeometry`: face-plane gaps, squared
distances to each face rectangle, signed distance, per-face sphere areas); all terms and
rules read it.  Under ``jit`` XLA removes whatever the selected terms do not use.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import kinematics, metrics
from jaxgrasp.hands import Hand
from jaxgrasp.kinematics import (
    Kinematics,
    forward_kinematics,
    kinematics_parts,
    safe_normalize,
)
from jaxgrasp.objects import Box, to_local

__all__ = [
    "FitnessParams",
    "TipGeometry",
    "GraspContext",
    "make_context",
    "tip_geometry",
    "disc_rectangle_area",
    "face_areas",
    "sphere_area",
    "segment_distance2",
    "point_segment_distance2",
    "segment_hits_box",
    "segment_box_gap2",
    "segment_box_distance",
    "sphere_area_term",
    "triangle_area",
    "angle_spread",
    "contact_planes",
    "raccoon_angle",
    "TERMS",
    "DEFAULT_WEIGHTS",
    "RULES",
    "DEFAULT_RULES",
    "feasibility",
    "weighted_sum",
    "evaluate",
]

class FitnessParams(NamedTuple):
    """Numeric parameters of the fitness and the feasibility rules (a pytree).

    Attributes:
        sphere_radius: virtual-sphere radius, in; a scalar or one per finger ``[F]``.
            Default 0.375 in = the Salisbury fingertip radius, so a sphere touches the
            object exactly when the rubber fingertip does (the paper tunes it for tighter or
            looser grasps; larger spheres reward fingertips that stop short of the object).
        max_penetration: largest allowed fingertip penetration depth into the object,
            ``fingertip_radius - signed_distance(tip)``, in.  Default 0.05 in (1.3 mm: soft
            fingers sink a little, paper 4.6; a MuJoCo hold test of rigid fingers starts
            clean at about 1 mm, the field's target).
        min_tip_separation: fingertip centres closer than this are an intersection (paper
            rule 1), in.  ``None`` (default) means ``2 * hand.fingertip_radius``.
        max_link_depth: largest allowed depth of a link capsule's surface inside the
            object, in (default 1/32 in = 0.8 mm: links are rigid).
        max_planes_per_sphere: per-sphere cap of the contact-plane count (paper: 3).
        finger_roles: ``(finger1, finger2, thumb)`` finger indices used by the triangle
            terms and the paper's layout rules (default ``(0, 1, 2)``, Salisbury order).
        contact_gate: when true (default), the triangle terms count only for a grasp whose
            every virtual sphere touches the object: otherwise ``triangle_area`` is 0 and
            ``angle_spread`` its worst value ``pi sqrt(2) / 3``. Without the gate the
            paper's plain sum is maximised by spreading the open hand as wide as it goes
            (a triangle of about 26 in^2 beats any contact, at most 3 x pi R^2 = 2.4 in^2
            of sphere area for R = 0.5 in); the paper's triangle is that of a grasp.
        contact_depth: how far a virtual sphere must reach past a face (its distance to the
            face rectangle ``< R - contact_depth``) for that face to count as touched by
            ``contact_planes``, ``raccoon_angle`` and the contact gate; in, default 1/64
            (0.4 mm).
            With 0 a sphere grazing a corner tangentially would "grab" three planes with no
            contact area at all, which the search exploits.
        palm_clearance: the palm is the plane ``z = 0`` of the hand frame (fingers reach
            towards +z); rule ``palm`` requires every joint and link end at least this high
            (in, default 0) and every fingertip sphere above the plane.
        thick_box: a promise (Python bool, default False) that every box this fitness sees
            has all half extents at least every sphere radius, as every preset does.  The
            sphere-area term then computes only the three faces near each centre (exact under
            the promise, about 1.6x faster generations on a CPU); a box that breaks it gets a
            NaN sphere area (so a NaN fitness, which the engine treats as infeasible) instead
            of a wrong one.  A box known at trace time (bound into the fitness rather than
            passed as a jit argument) is checked directly and needs no promise.
            :func:`jaxgrasp.run.build` sets it from the configured box.
    """

    sphere_radius: Any = 0.375
    max_penetration: Any = 0.05
    min_tip_separation: Any = None
    max_link_depth: Any = 1.0 / 32.0
    max_planes_per_sphere: Any = 3
    finger_roles: tuple[int, int, int] = (0, 1, 2)
    contact_gate: bool = True
    contact_depth: Any = 1.0 / 64.0
    palm_clearance: Any = 0.0
    thick_box: bool = False


class TipGeometry(NamedTuple):
    """Fingertip geometry relative to the box, shared by terms and rules (box frame, in).

    Attributes:
        local_tips: ``[F, 3]`` fingertip (= virtual-sphere) centres in the box frame.
        local_dirs: ``[F, 3]`` distal directions in the box frame (unit or zero).
        radius: ``[F]`` virtual-sphere radius per finger.
        plane_gap: ``[F, 6]`` signed distance from each centre to each face plane
            ``s * p_a - h_a`` (positive on the outer side of the face).
        rect_dist2: ``[F, 6]`` squared distance from each centre to each face rectangle.
        sdf: ``[F]`` signed distance of each centre to the box (negative inside).
        face_areas: ``[F, 6]`` area of each face inside each virtual sphere, in^2.
    """

    local_tips: jax.Array
    local_dirs: jax.Array
    radius: jax.Array
    plane_gap: jax.Array
    rect_dist2: jax.Array
    sdf: jax.Array
    face_areas: jax.Array


class GraspContext(NamedTuple):
    """Everything a fitness term or rule may use.

    Attributes:
        hand: the :class:`~jaxgrasp.hands.Hand`.
        kin: :class:`~jaxgrasp.kinematics.Kinematics` of the genome (hand frame).
        box: the :class:`~jaxgrasp.objects.Box`.
        params: :class:`FitnessParams`.
        geom: :class:`TipGeometry` (``None``: computed on demand by the terms).
    """

    hand: Hand
    kin: Kinematics
    box: Box
    params: FitnessParams
    geom: TipGeometry | None = None


# ----------------------------------------------------------------------------- geometry
# Implementation note (speed on XLA:CPU, where the fitness is vmapped over ~800 genomes):
# vectors are handled as tuples of their three components and per-face quantities as ``[F, 2]``
# arrays (the two faces of one axis), so that the vmapped computation is elementwise; batched
# 3 x 3 dots, reductions over a trailing axis of 3 or 6, concatenations and gathers each cost
# more than the arithmetic they stand for.  The public arrays (``Kinematics``,
# ``TipGeometry``) are still built; under ``jit`` XLA drops whatever no term or rule reads.


def _sqrt0(x):
    """``sqrt(max(x, 0))`` (value-safe)."""
    return jnp.sqrt(jnp.maximum(x, 0.0))


_TAN_PI_8 = 0.41421356237309503
_PI_2 = 0.5 * math.pi
_PI_4 = 0.25 * math.pi


def _atan2_nonneg(y, x):
    """``atan2(y, x)`` for ``y, x >= 0`` (an angle in ``[0, pi/2]``; ``(0, 0) -> 0``).

    One division and one polynomial instead of XLA's general ``atan2``: with
    ``lo = min(x, y)``, ``hi = max(x, y)`` the angle ``atan(lo / hi)`` in ``[0, pi/4]`` is
    reduced to ``|z| <= tan(pi/8)`` (``z = lo/hi``, or ``(lo - hi)/(lo + hi)`` plus ``pi/4``),
    where the float32 minimax polynomial of Cephes ``atanf`` is accurate to about 1 ulp
    (total error below 2e-7 rad); ``y > x`` gives ``pi/2 - atan(x/y)``.  Other dtypes
    (float64 under x64) use ``jnp.arctan2``, keeping their full precision.
    """
    if jnp.result_type(y, x) != jnp.float32:
        return jnp.arctan2(y, x)
    lo = jnp.minimum(x, y)
    hi = jnp.maximum(x, y)
    small = lo <= _TAN_PI_8 * hi
    num = jnp.where(small, lo, lo - hi)
    den = jnp.where(small, hi, lo + hi)
    z = num / jnp.where(den > 0.0, den, 1.0)
    zz = z * z
    poly = (((8.05374449538e-2 * zz - 1.38776856032e-1) * zz + 1.99777106478e-1) * zz
            - 3.33329491539e-1)
    a = poly * zz * z + z
    a = jnp.where(small, a, a + _PI_4)
    return jnp.where(y > x, _PI_2 - a, a)


def _quadrant_area(x, y, r, r2):
    """Signed area of ``disc(0, r) ∩ [0, x] × [0, y]`` (sign = sign(x) sign(y)).

    With ``X = min(|x|, r)``, ``Y = min(|y|, r)``, ``sX = sqrt(r^2 - X^2)``,
    ``u* = sqrt(r^2 - Y^2)`` (where the circle height equals ``Y``), ``m = min(X, u*)`` and
    ``P(t) = ∫_0^t sqrt(r^2 - u^2) du = (t sqrt(r^2 - t^2) + r^2 atan2(t, sqrt(r^2 - t^2))) / 2``
    the unsigned area is ``∫_0^X min(sqrt(r^2-u^2), Y) du = m Y + P(X) - P(m)``; since
    ``sqrt(r^2 - m^2) = M = max(sX, Y)`` the two arctangents merge into one:
    ``P(X) - P(m) = (X sX - m M)/2 + r^2/2 atan2(X M - sX m, sX M + X m)``.
    """
    ax = jnp.minimum(jnp.abs(x), r)
    ay = jnp.minimum(jnp.abs(y), r)
    sx = _sqrt0((r - ax) * (r + ax))
    ustar = _sqrt0((r - ay) * (r + ay))
    return jnp.sign(x) * jnp.sign(y) * _quadrant_core(ax, sx, ay, ustar, r2)


def _quadrant_core(ax, sx, ay, ustar, r2):
    """Unsigned quadrant area of :func:`_quadrant_area` from ``X, sX, Y, u*``."""
    m = jnp.minimum(ax, ustar)
    big_m = jnp.maximum(sx, ay)
    # both arguments are >= 0 exactly (m <= X, M >= sX, rounding is monotone)
    angle = _atan2_nonneg(ax * big_m - sx * m, sx * big_m + ax * m)
    return m * ay + 0.5 * (ax * sx - m * big_m) + 0.5 * r2 * angle


def _disc_rect(r2, x0, x1, y0, y1):
    """:func:`disc_rectangle_area` (broadcasting); the square roots of the four corners are
    shared (``sX`` depends on the corner's ``x`` only, ``u*`` on its ``y`` only)."""
    r2 = jnp.maximum(r2, 0.0)
    r = jnp.sqrt(r2)
    ax0 = jnp.minimum(jnp.abs(x0), r)
    ax1 = jnp.minimum(jnp.abs(x1), r)
    ay0 = jnp.minimum(jnp.abs(y0), r)
    ay1 = jnp.minimum(jnp.abs(y1), r)
    sx0 = _sqrt0((r - ax0) * (r + ax0))
    sx1 = _sqrt0((r - ax1) * (r + ax1))
    us0 = _sqrt0((r - ay0) * (r + ay0))
    us1 = _sqrt0((r - ay1) * (r + ay1))
    gx0, gx1, gy0, gy1 = jnp.sign(x0), jnp.sign(x1), jnp.sign(y0), jnp.sign(y1)
    area = (gx1 * gy1 * _quadrant_core(ax1, sx1, ay1, us1, r2)
            - gx0 * gy1 * _quadrant_core(ax0, sx0, ay1, us1, r2)
            - gx1 * gy0 * _quadrant_core(ax1, sx1, ay0, us0, r2)
            + gx0 * gy0 * _quadrant_core(ax0, sx0, ay0, us0, r2))
    # exact zero (not float32 round-off) when the disc misses the rectangle
    gx = jnp.maximum(jnp.maximum(x0, -x1), 0.0)
    gy = jnp.maximum(jnp.maximum(y0, -y1), 0.0)
    return jnp.where(gx * gx + gy * gy < r2, jnp.maximum(area, 0.0), 0.0)


def disc_rectangle_area(r2, x0, x1, y0, y1):
    """Area of the disc of squared radius ``r2`` centred at the origin ∩ ``[x0,x1]×[y0,y1]``.

    Closed form by inclusion–exclusion over the rectangle corners of signed quadrant areas
    ``G`` (see :func:`_quadrant_area`):
    ``A = G(x1, y1) - G(x0, y1) - G(x1, y0) + G(x0, y0)``.  Broadcasts over all arguments
    (``x0 <= x1``, ``y0 <= y1``, ``r2 >= 0`` clamped); in^2 for inputs in inches.  Exactly
    0 when the disc misses the rectangle (distance from the centre to it ``>= r``).
    """
    return _disc_rect(r2, x0, x1, y0, y1)


_SIGNS2 = np.array([1.0, -1.0])  # the faces (+a, -a) of one axis a


def _comps(v):
    """The three components ``v[..., i]`` of a ``[..., 3]`` array."""
    return v[..., 0], v[..., 1], v[..., 2]


def _local_c(box: Box, v, translate: bool = True):
    """Box-frame components ``R^T (v - c)`` of hand-frame components ``v = (x, y, z)``."""
    r = box.rotation
    d = tuple(v[k] - box.position[k] for k in range(3)) if translate else v
    return tuple(d[0] * r[0, i] + d[1] * r[1, i] + d[2] * r[2, i] for i in range(3))


def _axis_gaps(h, p):
    """Per axis ``a``: ``[..., 2]`` plane gaps ``s p_a - h_a`` of faces ``(+a, -a)``."""
    signs = _SIGNS2.astype(p[0].dtype)
    return tuple(p[a][..., None] * signs - h[a] for a in range(3))


def _per_face(v, shift: int):
    """``[..., 6]`` per-face copies of axis ``(a + shift) % 3`` of ``v [..., 3]``, where ``a`` is
    the face's normal axis (faces ``+x, -x, +y, -y, +z, -z``); gather-free."""
    if shift:
        v = jnp.concatenate([v[..., shift:], v[..., :shift]], axis=-1)
    return jnp.repeat(v, 2, axis=-1)


_SIGNS6 = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


def _faces6(per_axis):
    """``[..., 6]`` (faces ``+x, -x, +y, -y, +z, -z``) from three ``[..., 2]`` arrays."""
    return jnp.concatenate(per_axis, axis=-1)


def _face_areas_local(h, p, radius):
    """Per-face areas ``[..., 6]`` inside spheres at box-frame centres ``p [..., 3]``.

    Face ``k`` (axis ``a``, sign ``s``): ``d = s p_a - h_a`` (plane gap), disc radius^2
    ``rho^2 = R^2 - d^2 = (R - |d|)(R + |d|)``, disc centre ``(p_b, p_c)`` in the face plane,
    face rectangle ``[-h_b, h_b] × [-h_c, h_c]``.
    """
    # one [..., 6] computation for all faces: under vmap XLA fuses it into a few loops
    # (separate per-axis pieces made it re-run the producers inside every consumer)
    gap = _per_face(p, 0) * jnp.asarray(_SIGNS6, p.dtype) - _per_face(h, 0)
    ad = jnp.abs(gap)
    r = radius[..., None]
    rho2 = (r - ad) * (r + ad)
    hb, hc = _per_face(h, 1), _per_face(h, 2)
    pb, pc = _per_face(p, 1), _per_face(p, 2)
    return _disc_rect(rho2, -hb - pb, hb - pb, -hc - pc, hc - pc)


def face_areas(box: Box, centers: jax.Array, radius) -> jax.Array:
    """Area (in^2) of each box face inside each sphere: ``[..., 6]`` for ``centers [..., 3]``.

    Faces ordered ``+x, -x, +y, -y, +z, -z`` of the box frame; ``radius`` (in) is a scalar
    or broadcastable to ``centers.shape[:-1]``.
    """
    p = to_local(box, centers)
    radius = jnp.broadcast_to(jnp.asarray(radius, dtype=p.dtype), p.shape[:-1])
    return _face_areas_local(box.half_extents, p, radius)


def sphere_area(box: Box, centers: jax.Array, radius) -> jax.Array:
    """Exact area (in^2) of the box surface inside each sphere, ``[...]`` for ``centers [..., 3]``.

    Sum over the six faces of the area of the disc of radius ``sqrt(R^2 - d^2)`` (``d`` the
    distance of the centre to the face plane) clipped to the face rectangle
    (:func:`disc_rectangle_area`).  ``centers`` in the hand frame (in), any leading batch
    shape; ``radius`` (in) scalar or broadcastable to ``centers.shape[:-1]``.
    Examples: centre on a face: ``pi R^2``; on an edge midpoint: ``pi R^2``; on a corner:
    ``3 pi R^2 / 4``; a sphere containing the box: the whole surface area.
    """
    return jnp.sum(face_areas(box, centers, radius), axis=-1)


class _GeomParts(NamedTuple):
    """Component form of a :class:`TipGeometry` (private): ``p``, ``u`` 3-tuples of ``[F]``;
    ``gap``, ``rect2`` 3-tuples (axes) of ``[F, 2]`` (faces ``+a, -a``); ``sdf [F]``.  The
    face areas are computed as one ``[F, 6]`` array (``TipGeometry.face_areas``)."""

    p: tuple
    u: tuple
    gap: tuple
    rect2: tuple
    sdf: jax.Array


class _TipGeometry(TipGeometry):
    """:class:`TipGeometry` that also carries its component form (``_parts``, private)."""


_TipGeometry.__name__ = _TipGeometry.__qualname__ = "TipGeometry"


def _tip_parts(hand: Hand, kin: Kinematics, box: Box, params: FitnessParams):
    kp = kinematics_parts(kin)
    tips = kp.tips if kp is not None else _comps(kin.fingertips)
    dirs = kp.dirs if kp is not None else _comps(kin.distal_directions)
    h = _comps(box.half_extents)
    # the centres and directions stored once, not re-run inside every consumer fusion
    p = kinematics.store_once(_local_c(box, tips), box.size[0])
    u = kinematics.store_once(_local_c(box, dirs, translate=False), box.size[0])
    radius = jnp.broadcast_to(jnp.asarray(params.sphere_radius, dtype=p[0].dtype),
                              p[0].shape)
    d = tuple(jnp.abs(p[i]) - h[i] for i in range(3))
    out2 = tuple(jnp.square(jnp.maximum(v, 0.0)) for v in d)
    out2_sum = out2[0] + out2[1] + out2[2]
    gap = _axis_gaps(h, p)
    rect2 = tuple(jnp.square(gap[a]) + jnp.maximum(out2_sum - out2[a], 0.0)[..., None]
                  for a in range(3))
    sdf = jnp.sqrt(out2_sum) + jnp.minimum(jnp.maximum(jnp.maximum(d[0], d[1]), d[2]), 0.0)
    return _GeomParts(p, u, gap, rect2, sdf), radius


def tip_geometry(hand: Hand, kin: Kinematics, box: Box, params: FitnessParams) -> TipGeometry:
    """Compute :class:`TipGeometry` once for the fingertips of ``kin`` (see there)."""
    parts, radius = _tip_parts(hand, kin, box, params)
    local_tips = jnp.stack(parts.p, axis=-1)
    geom = _TipGeometry(
        local_tips=local_tips,
        local_dirs=jnp.stack(parts.u, axis=-1),
        radius=radius,
        plane_gap=_faces6(parts.gap),
        rect_dist2=_faces6(parts.rect2),
        sdf=parts.sdf,
        face_areas=_face_areas_local(box.half_extents, local_tips, radius),
    )
    geom._parts = parts
    geom._shared = {}
    return geom


def make_context(hand: Hand, q: jax.Array, box: Box,
                 params: FitnessParams | None = None) -> GraspContext:
    """Forward kinematics of genome ``q [F, J]`` (rad) and the shared tip geometry."""
    params = FitnessParams() if params is None else params
    kin = forward_kinematics(hand, q)
    return GraspContext(hand, kin, box, params, tip_geometry(hand, kin, box, params))


def _geom(ctx: GraspContext) -> TipGeometry:
    if ctx.geom is not None:
        return ctx.geom
    return tip_geometry(ctx.hand, ctx.kin, ctx.box, ctx.params)


def _shared(ctx: GraspContext, name: str, fn: Callable[[GraspContext], jax.Array]):
    """``fn(ctx)``, computed once per context for the terms that share it (the Q1 of
    ``epsilon``, ``epsilon_fc`` and ``force_closure_bonus``): kept beside the context's
    tip geometry, which belongs to one genome.  A jitted report of every term then traces
    and compiles one Q1 instead of three: XLA's common-subexpression pass would merge the
    copies, but tracing, lowering and the passes before it handle all three (the report of
    ``GraspProblem.evaluate`` compiled in 11.5 s with three, 7.6 s with one, py3.11 CPU)."""
    memo = getattr(ctx.geom, "_shared", None)
    if memo is None:
        return fn(ctx)
    if name not in memo:
        memo[name] = fn(ctx)
    return memo[name]


def _geom_parts(ctx: GraspContext) -> _GeomParts:
    """Component form of the context's tip geometry (its own parts, or slices of its arrays
    for a geometry not made by :func:`tip_geometry`)."""
    g = _geom(ctx)
    parts = getattr(g, "_parts", None)
    if parts is not None:
        return parts
    axes = lambda x: tuple(x[..., 2 * a:2 * a + 2] for a in range(3))
    return _GeomParts(_comps(g.local_tips), _comps(g.local_dirs), axes(g.plane_gap),
                      axes(g.rect_dist2), g.sdf)


def _kin_tips(kin: Kinematics):
    kp = kinematics_parts(kin)
    return kp.tips if kp is not None else _comps(kin.fingertips)


def _kin_segments(kin: Kinematics):
    """``(starts, ends)``: per joint ``j`` the components ``(x, y, z)`` of ``[F]`` arrays."""
    kp = kinematics_parts(kin)
    if kp is not None:
        return kp.joints, kp.joints[1:] + [kp.tips]
    j_count = kin.segment_starts.shape[-2]
    return ([_comps(kin.segment_starts[..., j, :]) for j in range(j_count)],
            [_comps(kin.segment_ends[..., j, :]) for j in range(j_count)])


def _dot_c(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _point_segment_d2_c(x, a, b, eps: float = 1e-12):
    d = tuple(v - u for u, v in zip(a, b, strict=True))
    dd = _dot_c(d, d)
    ok = dd > eps
    xa = tuple(u - v for u, v in zip(x, a, strict=True))
    t = jnp.where(ok, jnp.clip(_dot_c(xa, d) / jnp.where(ok, dd, 1.0), 0.0, 1.0), 0.0)
    # x - (a + d t), as in the array form
    diff = tuple(x[i] - (a[i] + d[i] * t) for i in range(3))
    return _dot_c(diff, diff)


def point_segment_distance2(x, a, b, eps: float = 1e-12):
    """Squared distance from points ``x`` to segments ``a -> b`` (all ``[..., 3]``) -> ``[...]``.

    Degenerate segments (``a == b``) give the point distance.
    """
    x, a, b = jnp.broadcast_arrays(x, a, b)
    return _point_segment_d2_c(_comps(x), _comps(a), _comps(b), eps)


def _segment_d2_c(p1, q1, p2, q2, eps: float = 1e-12):
    d1 = tuple(v - u for u, v in zip(p1, q1, strict=True))
    d2 = tuple(v - u for u, v in zip(p2, q2, strict=True))
    r = tuple(u - v for u, v in zip(p1, p2, strict=True))
    a = _dot_c(d1, d1)
    e = _dot_c(d2, d2)
    f = _dot_c(d2, r)
    c = _dot_c(d1, r)
    b = _dot_c(d1, d2)
    a_ok = a > eps
    e_ok = e > eps
    # three independent reciprocals instead of five chained divisions (each division is a
    # fusion boundary on XLA:CPU); x * (1/y) differs from x / y by at most an ulp
    inv_a = 1.0 / jnp.where(a_ok, a, 1.0)
    inv_e = 1.0 / jnp.where(e_ok, e, 1.0)
    denom = a * e - b * b
    den_ok = denom > 0.0
    inv_den = 1.0 / jnp.where(den_ok, denom, 1.0)
    s = jnp.where(den_ok, jnp.clip((b * f - c * e) * inv_den, 0.0, 1.0), 0.0)
    t = (b * s + f) * inv_e
    s_only = jnp.clip(-c * inv_a, 0.0, 1.0)  # also the clamp for t < 0 (and: first is a point)
    s = jnp.where(t < 0.0, s_only, jnp.where(t > 1.0, jnp.clip((b - c) * inv_a, 0.0, 1.0), s))
    t = jnp.clip(t, 0.0, 1.0)
    t_only = jnp.clip(f * inv_e, 0.0, 1.0)   # first segment is a point
    s = jnp.where(a_ok, jnp.where(e_ok, s, s_only), 0.0)
    t = jnp.where(a_ok, jnp.where(e_ok, t, 0.0), jnp.where(e_ok, t_only, 0.0))
    diff = tuple((p1[i] + d1[i] * s) - (p2[i] + d2[i] * t) for i in range(3))
    return _dot_c(diff, diff)


def segment_distance2(p1, q1, p2, q2, eps: float = 1e-12):
    """Squared distance between segments ``p1 -> q1`` and ``p2 -> q2`` (``[..., 3]``) -> ``[...]``.

    Ericson, *Real-Time Collision Detection*, 5.1.9 (clamped closest points), written
    branch-free: degenerate (point) segments and parallel segments are handled, every
    division is guarded, so the value is never NaN.
    """
    p1, q1, p2, q2 = jnp.broadcast_arrays(p1, q1, p2, q2)
    return _segment_d2_c(_comps(p1), _comps(q1), _comps(p2), _comps(q2), eps)


def _hits_box_c(a, b, h, eps: float = 1e-12):
    """:func:`segment_hits_box` on components (``h`` already clamped at 0)."""
    t_enter, t_exit, par_ok, point = 0.0, 1.0, True, True
    for i in range(3):
        d = b[i] - a[i]
        par = jnp.abs(d) <= eps
        inv = 1.0 / jnp.where(par, 1.0, d)  # one reciprocal per axis (an ulp from a division)
        t0 = (-h[i] - a[i]) * inv
        t1 = (h[i] - a[i]) * inv
        t_enter = jnp.maximum(t_enter, jnp.where(par, -jnp.inf, jnp.minimum(t0, t1)))
        t_exit = jnp.minimum(t_exit, jnp.where(par, jnp.inf, jnp.maximum(t0, t1)))
        par_ok = par_ok & (~par | (jnp.abs(a[i]) < h[i]))
        point = point & par
    return par_ok & ((t_enter < t_exit) | point)


def segment_hits_box(a, b, half_extents, eps: float = 1e-12):
    """Whether segments ``a -> b`` (``[..., 3]``, box frame) enter the open box ``|x| < h``.

    Slab test: per axis the parameter interval inside the slab; the segment enters when
    ``max(0, t_enter) < min(1, t_exit)`` (segments parallel to a slab must lie strictly
    inside it).  ``h <= 0`` on any axis means an empty box (never hit).  -> bool ``[...]``.
    """
    h = jnp.maximum(half_extents, 0.0)
    a, b = jnp.broadcast_arrays(a, b)
    return _hits_box_c(_comps(a), _comps(b), _comps(h), eps)


# ----------------------------------------------------------------------------- terms


def sphere_area_term(ctx: GraspContext) -> jax.Array:
    """Virtual spheres (paper 4.1): total object surface area inside the fingertip spheres.

    ``sum_f sphere_area(box, tip_f, R_f)``, in^2 (one sphere per finger, centred on the
    fingertip centre, radius ``params.sphere_radius``).  Maximise.
    """
    g = _geom(ctx)
    parts = getattr(g, "_parts", None)
    if parts is None:
        return jnp.sum(g.face_areas)
    known = thick_box(ctx.box, ctx.params.sphere_radius)
    promised = _known(ctx.params.thick_box)
    if not (known or (promised is not None and bool(promised))):
        return jnp.sum(g.face_areas)
    area = _near_face_area(ctx.box, parts.p, g.radius)
    if known:
        return area
    # a promise about a box not known at trace time: a broken one gives NaN, not a wrong area
    return jnp.where(jnp.min(ctx.box.size) / 2.0 >= jnp.max(g.radius), area, jnp.nan)


def _known(x):
    """``x`` as a NumPy array when its value is known at trace time, else ``None``."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except (TypeError, jax.errors.TracerArrayConversionError,
            jax.errors.ConcretizationTypeError):
        return None


def thick_box(box: Box, radius) -> bool:
    """True when the box and radii are known at trace time and every half extent is at
    least every sphere radius (``radius`` in, scalar or ``[F]``).

    Then the face of axis ``a`` on the far side of a sphere centre lies at distance
    ``|p_a| + h_a >= R`` from it and holds no area, so :func:`sphere_area_term` computes only
    the three near faces (half of the six-face work, exact).  A box passed to a jitted
    function as an argument is a tracer: it gets the six-face form unless
    ``FitnessParams.thick_box`` promises thickness.
    """
    size, r = _known(box.size), _known(radius)
    return (size is not None and r is not None and size.ndim == 1
            and bool(np.min(size) / 2.0 >= np.max(r)))


def _near_face_area(box: Box, p, radius) -> jax.Array:
    """:func:`sphere_area_term` for a :func:`thick_box`: near faces only, one scalar chain per
    finger (``p``: box-frame centres, 3-tuple of ``[F]``; ``radius [F]``), in^2.

    The per-finger operands pass an optimization barrier: stored once, as a ``lax.cond``
    branch would get them, instead of being recomputed inside every consumer fusion
    (measured 1.04 -> 0.82 ms per paper generation, py3.12 CPU).
    """
    size = _known(box.size)
    h = ([float(v) / 2.0 for v in size] if size is not None
         else [box.half_extents[a] for a in range(3)])
    fingers = [([p[a][..., f] for a in range(3)], radius[..., f]) for f in range(p[0].shape[-1])]
    fingers = jax.lax.optimization_barrier(fingers)
    total = 0.0
    for pf, r in fingers:
        for a in range(3):
            b, c = (a + 1) % 3, (a + 2) % 3
            ad = jnp.abs(jnp.abs(pf[a]) - h[a])
            total = total + _disc_rect((r - ad) * (r + ad), -h[b] - pf[b], h[b] - pf[b],
                                       -h[c] - pf[c], h[c] - pf[c])
    return total


def _roles(ctx: GraspContext):
    f1, f2, th = ctx.params.finger_roles
    return f1, f2, th


def _triangle(ctx: GraspContext):
    f1, f2, th = _roles(ctx)
    t = _kin_tips(ctx.kin)
    a, b, c = (tuple(v[..., i] for v in t) for i in (f1, f2, th))
    ab = tuple(v - u for u, v in zip(a, b, strict=True))
    ac = tuple(v - u for u, v in zip(a, c, strict=True))
    bc = tuple(v - u for u, v in zip(b, c, strict=True))
    cr = (ab[1] * ac[2] - ab[2] * ac[1], ab[2] * ac[0] - ab[0] * ac[2],
          ab[0] * ac[1] - ab[1] * ac[0])
    two_s = jnp.sqrt(_dot_c(cr, cr))  # 2 * area; sqrt(0) = 0 is value-safe
    return two_s, ab, ac, bc


def _reach2(ctx: GraspContext) -> jax.Array:
    """``[F]`` squared contact reach ``max(R - contact_depth, 0)^2`` of each virtual sphere."""
    g = _geom(ctx)
    return jnp.square(jnp.maximum(g.radius - ctx.params.contact_depth, 0.0))


def all_spheres_touch(ctx: GraspContext) -> jax.Array:
    """True when every virtual sphere touches the object (reaches ``contact_depth`` into a face
    rectangle; bool scalar)."""
    return jnp.all(_min_rect2(_geom_parts(ctx)) < _reach2(ctx))


def _min_rect2(parts: _GeomParts) -> jax.Array:
    """``[F]`` distance^2 from each centre to the nearest face rectangle."""
    r = parts.rect2
    return jnp.minimum(jnp.minimum(jnp.minimum(r[0][..., 0], r[0][..., 1]),
                                   jnp.minimum(r[1][..., 0], r[1][..., 1])),
                       jnp.minimum(r[2][..., 0], r[2][..., 1]))


def triangle_area(ctx: GraspContext) -> jax.Array:
    """Triangle area (paper 4.2): ``|(b - a) × (c - a)| / 2`` of the fingertips, in^2.

    The triangle's vertices are the fingertips of ``params.finger_roles`` (finger 1,
    finger 2, thumb); for hands with more fingers choose the three in ``finger_roles``
    (or add an own term).  With ``params.contact_gate`` it is 0 unless every virtual
    sphere touches the object.  Maximise.
    """
    two_s, _, _, _ = _triangle(ctx)
    counts = ~jnp.asarray(ctx.params.contact_gate, bool) | all_spheres_touch(ctx)
    return jnp.where(counts, 0.5 * two_s, 0.0)


def angle_spread(ctx: GraspContext) -> jax.Array:
    """Triangle angles (paper 4.3): population std of the fingertip triangle's angles, rad.

    Angles via ``atan2(|AB × AC|, AB · AC)`` (the cross norm is the same ``2 S`` at every
    vertex): ``alpha = atan2(2S, AB·AC)``, ``beta = atan2(2S, -AB·BC)``,
    ``gamma = pi - alpha - beta``; ``std = sqrt(mean((theta - pi/3)^2))``.  Equilateral -> 0.
    Degenerate triangles (collinear or coincident tips) give angles ``(0, 0, pi)``, the
    largest spread ``pi sqrt(2)/3``, as does a grasp with ``params.contact_gate`` whose
    spheres do not all touch the object.  Minimise (default weight -1).
    """
    two_s, ab, ac, bc = _triangle(ctx)
    alpha = jnp.arctan2(two_s, _dot_c(ab, ac))
    beta = jnp.arctan2(two_s, -_dot_c(ab, bc))
    gamma = math.pi - alpha - beta
    third = math.pi / 3.0
    var = (jnp.square(alpha - third) + jnp.square(beta - third) + jnp.square(gamma - third)) / 3.0
    spread = jnp.sqrt(jnp.maximum(var, 0.0))
    counts = ~jnp.asarray(ctx.params.contact_gate, bool) | all_spheres_touch(ctx)
    return jnp.where(counts, spread, WORST_ANGLE_SPREAD)


WORST_ANGLE_SPREAD = math.pi * math.sqrt(2.0) / 3.0  # angles (0, 0, pi)


def contact_planes(ctx: GraspContext) -> jax.Array:
    """Multiple object planes (paper 4.4): number of faces touched by the virtual spheres.

    A face is touched when the sphere reaches ``params.contact_depth`` past the face
    *rectangle* (distance from the centre to the rectangle ``< R - contact_depth``; with
    depth 0 this is a positive disc ∩ face area).  Per sphere
    the count is capped at ``params.max_planes_per_sphere`` (3); summed over fingers
    (maximum 9 for three fingers).  Count (float).  Maximise.
    """
    parts = _geom_parts(ctx)
    reach2 = _reach2(ctx)
    count = 0.0
    for r in parts.rect2:
        dtype = r.dtype
        count = count + ((r[..., 0] < reach2).astype(dtype) + (r[..., 1] < reach2).astype(dtype))
    return jnp.sum(jnp.minimum(count, ctx.params.max_planes_per_sphere))


def raccoon_angle(ctx: GraspContext) -> jax.Array:
    """Raccoon grasping (paper 4.5): angle between each distal link and the surface it touches.

    The surface a finger touches is the face nearest its fingertip centre (smallest
    distance to the face rectangle; on exact ties, e.g. a centre on an edge or corner, the
    tied face giving the largest angle).  The angle between the
    distal direction ``u`` and that face's plane is ``asin(|u · n|)`` in ``[0, pi/2]``
    (``pi/2`` = perpendicular to the surface), computed as the well-conditioned
    ``atan2(|u · n|, |u - (u · n) n|)``.  Fingers whose virtual sphere touches no face
    contribute 0.  Sum over fingers, rad (maximum ``F pi/2``).  Maximise.
    """
    parts = _geom_parts(ctx)
    d2min = _min_rect2(parts)                                               # [F]
    u2 = tuple(jnp.square(v) for v in parts.u)
    # faces +a and -a share (u . n)^2 = u_a^2 and |u - (u . n) n|^2 = u_b^2 + u_c^2, so the
    # tied face with the largest angle is the first axis (of those with a nearest face)
    # with the largest u_a^2: a running select, no argmax/gather
    best = un2 = ut2 = None
    for a in range(3):
        r = parts.rect2[a]
        nearest = (r[..., 0] <= d2min) | (r[..., 1] <= d2min)              # ties: all of them
        normal2 = u2[a]                                                     # (u . n)^2
        tangent2 = u2[(a + 1) % 3] + u2[(a + 2) % 3]                        # |u - (u.n) n|^2
        val = jnp.where(nearest, normal2, -1.0)
        if best is None:
            best, un2, ut2 = val, normal2, tangent2
        else:
            better = val > best
            best = jnp.where(better, val, best)
            un2 = jnp.where(better, normal2, un2)
            ut2 = jnp.where(better, tangent2, ut2)
    angle = _atan2_nonneg(jnp.sqrt(un2), jnp.sqrt(ut2))                     # = asin(|u . n|)
    touching = d2min < _reach2(ctx)
    return jnp.sum(jnp.where(touching, angle, 0.0))


def face_margin(ctx: GraspContext) -> jax.Array:
    """Face contact: how far inside a face each touching fingertip's contact point lies.

    ``sum_f min(margin_f, metrics.FACE_MARGIN_CAP)`` over the fingertips that touch the box
    (:func:`jaxgrasp.metrics.face_margins`: distance of the closest box point to the
    boundary of the fingertip's face; 0 on an edge or corner), in; at most
    ``F * FACE_MARGIN_CAP`` (0.6 in).  Maximise: fingertips on edges and corners roll off
    as soon as the hold test squeezes.
    """
    return metrics.face_margin_from_context(ctx)


def squeeze_rotation(ctx: GraspContext) -> jax.Array:
    """Squeeze balance: the object rotation the hold test's squeeze is predicted to cause.

    Linear compliance model of :func:`jaxgrasp.metrics.squeeze_response` (position-servo
    fingers pushing ``metrics.SQUEEZE_DEPTH_IN`` into the object along the contact normals;
    the free object settles where the fingertip forces balance), rad in
    ``[0, metrics.SQUEEZE_MAX_ROTATION]``; 0 when no fingertip touches.  Minimise (give it
    a negative weight): the hold test fails at 15 degrees, most of which the squeeze alone
    causes for unbalanced grasps.
    """
    return metrics.squeeze_rotation_from_context(ctx)


def epsilon(ctx: GraspContext) -> jax.Array:
    """Signed Ferrari-Canny Q1 of the fingertip contacts (dimensionless; maximise):
    :func:`jaxgrasp.metrics.epsilon_from_context`, computed once per context."""
    return _shared(ctx, "epsilon", metrics.epsilon_from_context)


EPSILON_FC_PENALTY = 10.0  # extra slope of ``epsilon_fc`` below Q1 = 0


def epsilon_fc(ctx: GraspContext) -> jax.Array:
    """Force-closure-first Q1: ``Q1 + EPSILON_FC_PENALTY * min(Q1, 0)`` (the ``epsilon``
    term's signed Q1, dimensionless; the Q1 is shared with it).

    Equal to ``epsilon`` for a force-closure grasp; below zero 11 times as steep, so that no
    other term can buy a grasp that is not force closure (in the hold test such grasps
    squeeze the object out).  Maximise.
    """
    q1 = epsilon(ctx)
    return q1 + EPSILON_FC_PENALTY * jnp.minimum(q1, 0.0)


def squeeze_limit(ctx: GraspContext) -> jax.Array:
    """Joint limits in the squeeze: how much of the hold test's squeeze step the joint limits
    clip away, summed over the touching fingertips (:func:`jaxgrasp.metrics.squeeze_limit_loss`;
    each finger 0 = free to squeeze, 1 = its whole step blocked), dimensionless ``[]`` in
    ``[0, F]``.  Minimise (negative weight): a finger pressed against a limit cannot squeeze,
    and every ``hold`` grasp with one failed the hold test (docs/physics.md).
    """
    return metrics.squeeze_limit_from_context(ctx)


#: ``force_closure_bonus`` pays out above this fitness Q1 (the ``epsilon`` term's cheap
#: estimate over-estimates the accurate Q1 of ``benchmarks.quality`` by up to ~0.12 on hold
#: objective grasps; docs/physics.md).
FORCE_CLOSURE_MARGIN = 0.05


def force_closure_bonus(ctx: GraspContext) -> jax.Array:
    """Force-closure step: ``1.0`` when the ``epsilon`` term's Q1 is at least
    ``FORCE_CLOSURE_MARGIN``, else ``0.0`` (float32 scalar, dimensionless; one Q1
    evaluation, shared with the ``epsilon`` term: :func:`_shared`).

    Unlike ``epsilon_fc`` it leaves the ordering of grasps on either side of the step alone:
    a positive weight ``w`` lifts every force-closure grasp by ``w`` over every grasp that is
    not.  Maximise.
    """
    q1 = epsilon(ctx)
    return jnp.where(q1 >= FORCE_CLOSURE_MARGIN, 1.0, 0.0).astype(jnp.float32)


TERMS: dict[str, Callable[[GraspContext], jax.Array]] = {
    "sphere_area": sphere_area_term,
    "triangle_area": triangle_area,
    "angle_spread": angle_spread,
    "contact_planes": contact_planes,
    "raccoon_angle": raccoon_angle,
    # Literature metrics (jaxgrasp.metrics), weight 0 unless asked for: the signed
    # Ferrari-Canny epsilon Q1 and the least singular value of the grasp matrix.
    "epsilon": epsilon,
    "grasp_isotropy": metrics.isotropy_from_context,
    # Physics-derived terms (weight 0 unless asked for; see docs/physics.md "Why grasps
    # fail"): contact points inside faces, and the predicted rotation under the squeeze.
    "face_margin": face_margin,
    "squeeze_rotation": squeeze_rotation,
    "epsilon_fc": epsilon_fc,
    "force_closure_bonus": force_closure_bonus,
    "squeeze_limit": squeeze_limit,
}

DEFAULT_WEIGHTS: dict[str, float] = {
    "sphere_area": 1.0,
    "triangle_area": 1.0,
    "angle_spread": -1.0,
    "contact_planes": 1.0,
    "raccoon_angle": 1.0,
}


# ----------------------------------------------------------------------------- rules
# Each rule returns True when the grasp SATISFIES it (is feasible with respect to it).


def rule_fingertip_separation(ctx: GraspContext) -> jax.Array:
    """Paper rule 1: every pair of fingertip centres is at least ``min_tip_separation`` apart.

    ``min_tip_separation`` defaults to ``2 * fingertip_radius`` (fingertip spheres do not
    overlap); the paper says "twice the sphere radius".
    """
    sep = ctx.params.min_tip_separation
    if sep is None:
        sep = 2.0 * ctx.hand.fingertip_radius
    t = _kin_tips(ctx.kin)
    n = t[0].shape[-1]
    ok = jnp.asarray(True)
    for a in range(n):
        for b in range(a + 1, n):
            diff = tuple(v[..., a] - v[..., b] for v in t)
            ok = ok & (_dot_c(diff, diff) >= jnp.square(sep))
    return ok


def rule_finger_order(ctx: GraspContext) -> jax.Array:
    """Paper rule 2: finger 2 must not be "to the right of" finger 1 (crossed fingers).

    With ``side = unit(base_f1 - base_f2)`` (``+y`` for the Salisbury hand) the rule fails
    when ``(tip_f2 - tip_f1) · side > 0`` (Salisbury: ``tip2.y > tip1.y``).
    """
    f1, f2, _ = _roles(ctx)
    b = ctx.hand.base_positions
    side = safe_normalize(b[f1] - b[f2])
    t = _kin_tips(ctx.kin)
    return _dot_c([v[..., f2] - v[..., f1] for v in t], _comps(side)) <= 0.0


def rule_thumb_opposition(ctx: GraspContext) -> jax.Array:
    """Paper rule 3: neither finger 1 nor finger 2 may be "in front of" the thumb.

    With ``fwd = unit(base_thumb - (base_f1 + base_f2)/2)`` (``+x`` for Salisbury) the rule
    fails when ``(tip_f - tip_thumb) · fwd > 0`` for ``f`` in {finger 1, finger 2}
    (Salisbury: a finger tip's ``x`` exceeds the thumb tip's ``x``).
    """
    f1, f2, th = _roles(ctx)
    b = ctx.hand.base_positions
    fwd = _comps(safe_normalize(b[th] - 0.5 * (b[f1] + b[f2])))
    t = _kin_tips(ctx.kin)
    return ((_dot_c([v[..., f1] - v[..., th] for v in t], fwd) <= 0.0)
            & (_dot_c([v[..., f2] - v[..., th] for v in t], fwd) <= 0.0))


def _static_link_lengths(hand: Hand):
    """``[F, J]`` numpy link lengths if the hand is concrete (they do not depend on ``q``)."""
    try:
        off = np.asarray(hand.joint_offsets)
        tip = np.asarray(hand.tip_offset)
    except (TypeError, jax.errors.TracerArrayConversionError):
        return None
    return np.linalg.norm(np.concatenate([off[:, 1:], tip[:, None]], axis=1), axis=-1)


def _collision_pairs(num_fingers: int, num_joints: int, lengths=None):
    """Static index pairs (Python ints) checked by :func:`rule_link_collision`.

    Link ``u = f J + j``.  Segment pairs: links of different fingers, and non-adjacent
    links of one finger.  Zero-length links (known statically, e.g. the Salisbury yaw link,
    a point at the proximal joint) are merged into the next link of their finger, which
    starts at the same point, and skipped.  Tip pairs: fingertip ``f`` vs the links of the
    other fingers, and fingertip pairs.
    """
    n = num_fingers * num_joints
    keep = [True] * n
    if lengths is not None:
        for u in range(n):
            f, j = divmod(u, num_joints)
            keep[u] = not (lengths[f, j] == 0.0 and j < num_joints - 1)
    seg = []
    for u in range(n):
        for v in range(u + 1, n):
            fu, ju = divmod(u, num_joints)
            fv, jv = divmod(v, num_joints)
            if not (keep[u] and keep[v]) or (fu == fv and abs(ju - jv) <= 1):
                continue
            seg.append((u, v))
    tip_seg = [(f, v) for f in range(num_fingers) for v in range(n)
               if keep[v] and v // num_joints != f]
    tip_tip = [(a, b) for a in range(num_fingers) for b in range(a + 1, num_fingers)]
    return seg, tip_seg, tip_tip


def rule_link_collision(ctx: GraspContext) -> jax.Array:
    """General capsule collision test (any hand): no two links and no fingertips overlap.

    Links are capsules of radius ``link_radius`` around their segments.  Fails when two
    capsules are closer than ``2 * link_radius`` (Ericson segment-segment distance; adjacent
    links of one finger are skipped, non-adjacent ones of the same finger are checked),
    when a fingertip sphere comes closer than ``fingertip_radius + link_radius`` to a link
    of another finger, or two fingertip spheres closer than ``2 * fingertip_radius``.
    Zero-length links are merged into the next link (see :func:`_collision_pairs`); for the
    Salisbury hand this leaves 12 link pairs, 12 tip-link pairs and 3 tip pairs.
    """
    hand, kin = ctx.hand, ctx.kin
    f, j = kin.segment_starts.shape[-3:-1]
    seg, tip_seg, tip_tip = _collision_pairs(f, j, _static_link_lengths(hand))
    starts, ends = _kin_segments(kin)
    t = _kin_tips(kin)
    rl, rt = hand.link_radius, hand.fingertip_radius
    # one elementwise evaluation per checked pair (slices of the [F] components): no
    # gathers, and none of the pairs that a broadcast [F, F] block would add
    at = lambda v, i: tuple(x[..., i] for x in v)
    ok = jnp.asarray(True)
    for u, v in seg:
        (fu, ju), (fv, jv) = divmod(u, j), divmod(v, j)
        d2 = _segment_d2_c(at(starts[ju], fu), at(ends[ju], fu),
                           at(starts[jv], fv), at(ends[jv], fv))
        ok = ok & (d2 >= jnp.square(2.0 * rl))
    for fu, v in tip_seg:
        fv, jv = divmod(v, j)
        d2 = _point_segment_d2_c(at(t, fu), at(starts[jv], fv), at(ends[jv], fv))
        ok = ok & (d2 >= jnp.square(rt + rl))
    for a, b in tip_tip:
        diff = tuple(x[..., a] - x[..., b] for x in t)
        ok = ok & (_dot_c(diff, diff) >= jnp.square(2.0 * rt))
    return ok


def rule_fingertip_penetration(ctx: GraspContext) -> jax.Array:
    """Fingertips may sink at most ``max_penetration`` into the object (paper 4.6).

    Penetration = ``fingertip_radius - signed_distance(box, tip)``; fails when it exceeds
    ``params.max_penetration`` for any finger.
    """
    pen = ctx.hand.fingertip_radius - _geom_parts(ctx).sdf
    return jnp.all(pen <= ctx.params.max_penetration)


def rule_palm(ctx: GraspContext) -> jax.Array:
    """Nothing goes through the palm (the plane ``z = 0`` of the hand frame).

    Every link end (joints and fingertip centres) has ``z >= params.palm_clearance`` and
    every fingertip sphere lies above the plane (``z >= fingertip_radius``).  Drop this rule
    for a hand whose palm is not the ``z = 0`` plane.
    """
    _, ends = _kin_segments(ctx.kin)
    links_ok = jnp.asarray(True)
    for e in ends:
        links_ok = links_ok & jnp.all(e[2] >= ctx.params.palm_clearance)
    tips_ok = jnp.all(_kin_tips(ctx.kin)[2] >= ctx.hand.fingertip_radius)
    return links_ok & tips_ok


def _box_sdf_order(p, h):
    """``sign(sdf) sdf^2`` of box-frame points (components ``p``): monotone in the signed
    distance, and needs no square root."""
    d = [jnp.abs(p[i]) - h[i] for i in range(3)]
    out2 = sum(jnp.square(jnp.maximum(di, 0.0)) for di in d)
    inside = jnp.minimum(jnp.maximum(jnp.maximum(d[0], d[1]), d[2]), 0.0)
    return out2 - jnp.square(inside)


GOLDEN_ITERATIONS = 18  # interval 0.618^18 = 1.7e-4 of the segment length


def segment_box_distance(a, b, half_extents, iterations: int = GOLDEN_ITERATIONS):
    """Smallest signed distance from segments ``a -> b`` (box frame, ``[..., 3]``) to the box.

    The signed distance of a convex set is convex, so along a segment it has one minimum:
    golden-section search over the segment parameter (``iterations`` steps, on the
    square-root-free order ``sign(d) d^2``), and both end points. Negative when the segment
    enters the box; in. Error at most ``0.618^iterations`` times the segment length.
    """
    a, b = jnp.broadcast_arrays(a, b)
    h = _comps(jnp.asarray(half_extents, a.dtype))
    return _segment_box_distance_c(_comps(a), _comps(b), h, iterations)


def _segment_box_distance_c(a, b, h, iterations: int = GOLDEN_ITERATIONS):
    g = (math.sqrt(5.0) - 1.0) / 2.0
    d = [b[i] - a[i] for i in range(3)]
    f = lambda t: _box_sdf_order([a[i] + t * d[i] for i in range(3)], h)
    lo, hi = jnp.zeros_like(a[0]), jnp.ones_like(a[0])
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = f(x1), f(x2)
    for _ in range(iterations):
        left = f1 < f2  # the minimum lies in [lo, x2]
        lo, hi = jnp.where(left, lo, x1), jnp.where(left, x2, hi)
        new = jnp.where(left, hi - g * (hi - lo), lo + g * (hi - lo))
        f_new = f(new)
        x1, x2 = jnp.where(left, new, x2), jnp.where(left, x1, new)
        f1, f2 = jnp.where(left, f_new, f2), jnp.where(left, f1, f_new)
    best = jnp.minimum(jnp.minimum(f1, f2), jnp.minimum(f(0.0), f(1.0)))
    return jnp.sign(best) * jnp.sqrt(jnp.abs(best))


def segment_box_gap2(a, b, half_extents, eps: float = 1e-12):
    """Exact squared distance from segments ``a -> b`` (box frame, ``[..., 3]``) to the box.

    0 when the segment touches or enters the box (use :func:`segment_box_distance` for the
    signed depth inside).  Along the segment the squared distance
    ``f(t) = sum_i e_i(t)^2``, ``e_i = p_i - clip(p_i, -h_i, h_i)``, is convex and
    continuously differentiable, and its half-slope ``g(t) = sum_i e_i(t) d_i`` is
    piecewise linear between the (at most six) parameters where the segment crosses a slab
    plane ``p_i = +-h_i``.  The minimiser is the root of ``g``: between the last crossing
    (or end point) with ``g <= 0`` and the first with ``g > 0`` the slope is linear, so one
    interpolation step finds it exactly.  Eight slope evaluations, no iteration; in^2.
    """
    a, b = jnp.broadcast_arrays(a, b)
    h = _comps(jnp.asarray(half_extents, a.dtype))
    return _segment_box_gap2_c(_comps(a), _comps(b), h, eps)


def _segment_box_gap2_c(a, b, h, eps: float = 1e-12):
    d = [b[i] - a[i] for i in range(3)]

    def excess(t):
        p = [a[i] + t * d[i] for i in range(3)]
        return [p[i] - jnp.clip(p[i], -h[i], h[i]) for i in range(3)]

    def slope(t):
        e = excess(t)
        return e[0] * d[0] + e[1] * d[1] + e[2] * d[2]

    zero = jnp.zeros_like(a[0])
    t_lo, g_lo = zero, slope(zero)
    t_hi, g_hi = zero + 1.0, slope(1.0)
    crossings = [zero]
    for i in range(3):
        moving = jnp.abs(d[i]) > eps
        inv = 1.0 / jnp.where(moving, d[i], 1.0)
        for s in (1.0, -1.0):
            crossings.append(jnp.where(moving, jnp.clip((s * h[i] - a[i]) * inv, 0.0, 1.0), 0.0))
    for t in crossings:
        g = slope(t)
        lower = (g <= 0.0) & (t > t_lo)
        upper = (g > 0.0) & (t < t_hi)
        t_lo, g_lo = jnp.where(lower, t, t_lo), jnp.where(lower, g, g_lo)
        t_hi, g_hi = jnp.where(upper, t, t_hi), jnp.where(upper, g, g_hi)
    rise = g_hi - g_lo
    step = jnp.where(rise > 0.0, -g_lo / jnp.where(rise > 0.0, rise, 1.0), 0.0)
    t_star = jnp.clip(t_lo + jnp.clip(step, 0.0, 1.0) * (t_hi - t_lo), 0.0, 1.0)
    e = excess(t_star)
    return e[0] * e[0] + e[1] * e[1] + e[2] * e[2]


def _static_greater(x, y) -> bool:
    """True when ``x`` and ``y`` are known at trace time and ``x > y`` everywhere."""
    x, y = _known(x), _known(y)
    return x is not None and y is not None and bool(np.all(x > y))


def rule_link_penetration(ctx: GraspContext) -> jax.Array:
    """No link capsule sinks deeper than ``max_link_depth`` into the object.

    For every link segment (axis from joint ``j`` to joint ``j + 1``; the distal one up to
    where the fingertip sphere covers the capsule, ``sqrt(r_tip^2 - r_link^2)`` before the
    fingertip centre) the smallest signed distance of its axis to the box must be at least
    ``need = link_radius - max_link_depth``.  Links are rigid: the default allows 1/32 in
    (0.8 mm); the soft fingertip has its own limit, ``max_penetration``.

    With ``need > 0`` known at trace time (the usual case) the test is the exact
    :func:`segment_box_gap2` ``>= need^2``; otherwise (a depth allowance of a whole link
    radius or more, or traced parameters) the signed :func:`segment_box_distance` (golden
    section, exact to 1e-4 of the segment length).  Zero-length links (the Salisbury yaw
    link, a point at the proximal joint, which starts the next link) are skipped.
    """
    box, hand = ctx.box, ctx.hand
    starts, ends = _kin_segments(ctx.kin)
    h = _comps(box.half_extents)
    r_link = hand.link_radius
    cover = jnp.sqrt(jnp.maximum(jnp.square(hand.fingertip_radius) - jnp.square(r_link), 0.0))
    need = r_link - ctx.params.max_link_depth
    # The usual case, a capsule that may only sink less than its radius (need > 0), is the
    # exact outside distance; a deeper allowance needs the signed depth (golden section).
    exact = _static_greater(r_link, ctx.params.max_link_depth)
    lengths = _static_link_lengths(hand)
    ok = jnp.asarray(True)
    last = len(starts) - 1
    for j, (s, e) in enumerate(zip(starts, ends, strict=True)):
        if j < last and lengths is not None and np.all(lengths[:, j] == 0.0):
            continue  # a point link (Salisbury yaw) is the start of the next link
        a, b = _local_c(box, s), _local_c(box, e)
        if j == last:  # stop where the fingertip sphere covers the capsule
            length = jnp.sqrt(sum(jnp.square(b[i] - a[i]) for i in range(3)))
            keep = jnp.maximum(1.0 - cover / jnp.maximum(length, 1e-9), 0.0)
            b = tuple(a[i] + keep * (b[i] - a[i]) for i in range(3))
        if exact:
            ok = ok & jnp.all(_segment_box_gap2_c(a, b, h) >= jnp.square(need))
        else:
            ok = ok & jnp.all(_segment_box_distance_c(a, b, h) >= need)
    return ok


RULES: dict[str, Callable[[GraspContext], jax.Array]] = {
    "fingertip_separation": rule_fingertip_separation,
    "finger_order": rule_finger_order,
    "thumb_opposition": rule_thumb_opposition,
    "link_collision": rule_link_collision,
    "fingertip_penetration": rule_fingertip_penetration,
    "link_penetration": rule_link_penetration,
    "palm": rule_palm,
}

DEFAULT_RULES: tuple[str, ...] = tuple(RULES)


def feasibility(ctx: GraspContext, rules: Sequence[str] | None = None,
                extra_rules: Mapping[str, Callable] | None = None):
    """Overall feasibility and the per-rule results.

    Args:
        ctx: the grasp context.
        rules: names from :data:`RULES` to apply (default: all, :data:`DEFAULT_RULES`);
            the paper-specific rules ``finger_order``/``thumb_opposition`` can be dropped
            for other hands.
        extra_rules: own rules ``name -> fn(ctx) -> bool`` (True = satisfied).

    Returns:
        ``(feasible, reasons)``: ``feasible`` a bool scalar (all rules satisfied) and
        ``reasons`` a dict ``name -> bool`` (True = the rule is satisfied).
    """
    rules = DEFAULT_RULES if rules is None else tuple(rules)
    unknown = [r for r in rules if r not in RULES]
    if unknown:
        raise ValueError(f"unknown rules {unknown}; valid rules: {sorted(RULES)}")
    fns = {name: RULES[name] for name in rules}
    fns.update(dict(extra_rules or {}))
    reasons = {name: jnp.asarray(fn(ctx), dtype=bool) for name, fn in fns.items()}
    feasible = jnp.asarray(True)
    for v in reasons.values():
        feasible = feasible & v
    return feasible, reasons


# ----------------------------------------------------------------------------- total


def resolve_terms(weights: Mapping[str, float] | None = None,
                  extra_terms: Mapping[str, Callable] | None = None):
    """Validated ``(weights, terms)`` dicts.

    ``weights=None`` means :data:`DEFAULT_WEIGHTS`; given weights are the full
    specification (built-in terms absent from it are dropped).  ``extra_terms`` adds or
    replaces terms (``name -> fn(ctx) -> scalar``); an extra term absent from ``weights``
    gets weight 1.

    Raises:
        ValueError: on a weight name that is no term (message lists valid names) or a
            non-finite weight; TypeError on a non-callable extra term.
    """
    terms = dict(TERMS)
    for name, fn in dict(extra_terms or {}).items():
        if not callable(fn):
            raise TypeError(f"extra term {name!r} must be callable(ctx) -> scalar")
        terms[name] = fn
    w = dict(DEFAULT_WEIGHTS if weights is None else weights)
    unknown = [k for k in w if k not in terms]
    if unknown:
        raise ValueError(f"unknown weight names {unknown}; valid names: {sorted(terms)}")
    for k, v in w.items():
        if not math.isfinite(float(v)):
            raise ValueError(f"weight {k!r} must be finite, got {v}")
    for name in dict(extra_terms or {}):
        w.setdefault(name, 1.0)
    return {k: float(v) for k, v in w.items()}, terms


def weighted_sum(ctx: GraspContext, weights: Mapping[str, float],
                 terms: Mapping[str, Callable] | None = None) -> jax.Array:
    """``sum_k w_k term_k(ctx)`` over the terms with non-zero weight (float32 scalar)."""
    terms = TERMS if terms is None else terms
    total = jnp.zeros((), dtype=ctx.kin.fingertips.dtype)
    for name, w in weights.items():
        if w != 0.0:
            total = total + w * jnp.asarray(terms[name](ctx), dtype=total.dtype)
    return total


def evaluate(q, hand: Hand, box: Box, params: FitnessParams | None = None,
             weights: Mapping[str, float] | None = None,
             extra_terms: Mapping[str, Callable] | None = None,
             rules: Sequence[str] | None = None,
             extra_rules: Mapping[str, Callable] | None = None):
    """Total fitness, feasibility and the raw components of genome ``q [F, J]`` (rad).

    Returns ``(total, feasible, components)``; ``components`` maps every term (built-in and
    extra, weighted or not) to its raw value.  See :class:`jaxgrasp.problem.GraspProblem`
    for the engine-facing wrapper.
    """
    w, terms = resolve_terms(weights, extra_terms)
    ctx = make_context(hand, q, box, params)
    components = {name: jnp.asarray(fn(ctx)) for name, fn in terms.items()}
    total = weighted_sum(ctx, w, {k: (lambda c, v=v: v) for k, v in components.items()})
    feasible, _ = feasibility(ctx, rules, extra_rules)
    return total, feasible, components
