"""Geometry primitives of the fitness: disc-rectangle areas, segment distances, segment-box tests.

Pure JAX, branch-free, never NaN for finite inputs, jit/vmap friendly; lengths in the caller's
unit (inches in jaxgrasp).  Most functions come in two forms: an array form (``[..., 3]``
vectors, public) and a component form (suffix ``_c``: a vector is a tuple of its three
component arrays), which the fitness uses because under ``vmap`` on XLA:CPU batched 3 x 3
dots, reductions over a trailing axis of 3, concatenations and gathers each cost more than
the arithmetic they stand for.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "safe_normalize",
    "convex_hull_2d",
    "comps",
    "dot_c",
    "vec_mat",
    "atan2_nonneg",
    "disc_rectangle_area",
    "point_segment_distance2",
    "segment_distance2",
    "segment_hits_box",
    "segment_box_gap2",
    "segment_box_distance",
    "GOLDEN_ITERATIONS",
]


def safe_normalize(v: jax.Array, eps: float = 1e-30) -> jax.Array:
    """``v / |v|`` along the last axis; a vector with ``|v|^2 <= eps`` becomes zero (never NaN)."""
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = n2 > eps
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def comps(v):
    """The three components ``v[..., i]`` of a ``[..., 3]`` array."""
    return v[..., 0], v[..., 1], v[..., 2]


def dot_c(a, b):
    """Dot product of two vectors in component form."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def vec_mat(v, m):
    """``v @ m`` for vectors ``v [..., 3]`` and a ``3 x 3`` matrix ``m``, written out as
    elementwise products: XLA:CPU runs a batched dot with a contraction of 3 slowly."""
    return jnp.stack([v[..., 0] * m[0, k] + v[..., 1] * m[1, k] + v[..., 2] * m[2, k]
                      for k in range(3)], axis=-1)


def _sqrt0(x):
    """``sqrt(max(x, 0))`` (value-safe)."""
    return jnp.sqrt(jnp.maximum(x, 0.0))


_TAN_PI_8 = 0.41421356237309503
_PI_2 = 0.5 * math.pi
_PI_4 = 0.25 * math.pi


# Cody-Waite split of pi/2 (Cephes): the first parts have short mantissas, so that
# j * part is exact in float32 for the quadrant numbers j of the arguments served here
_PIO2 = (1.5703125, 4.837512969970703125e-4, 7.549789948768648e-8)


def sincos(x):
    """``(sin x, cos x)`` (rad) with one shared range reduction and two short polynomials.

    XLA:CPU computes ``sin`` and ``cos`` with a scalar library call per element; this is
    vectorised arithmetic: ``x = j pi/2 + r`` with ``|r| <= pi/4`` (the three-part
    Cody-Waite reduction of Cephes ``sinf``), Cephes' float32 minimax polynomials for
    ``sin r`` and ``cos r`` (about 1 ulp), then the quadrant ``j mod 4`` picks and signs
    them.  Accurate to a few 1e-7 for ``|x|`` up to about 1e4 (the quadrature nodes it
    serves lie within a few pi); other dtypes use ``jnp.sin``/``jnp.cos``.
    """
    if jnp.result_type(x) != jnp.float32:
        return jnp.sin(x), jnp.cos(x)
    j = jnp.round(x * (2.0 / math.pi))
    r = ((x - j * _PIO2[0]) - j * _PIO2[1]) - j * _PIO2[2]
    z = r * r
    s = r + r * z * ((-1.9515295891e-4 * z + 8.3321608736e-3) * z - 1.6666654611e-1)
    c = 1.0 - 0.5 * z + z * z * ((2.443315711809948e-5 * z - 1.388731625493765e-3) * z
                                 + 4.166664568298827e-2)
    q = j.astype(jnp.int32) & 3
    swap = (q & 1) == 1
    sin = jnp.where(swap, c, s)
    cos = jnp.where(swap, s, c)
    return (jnp.where((q & 2) == 2, -sin, sin),
            jnp.where((q == 1) | (q == 2), -cos, cos))


def atan2_nonneg(y, x):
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


def atan2(y, x):
    """``atan2(y, x)`` in ``[-pi, pi]`` with IEEE signed zeros (``atan2(-0, -1) = -pi``,
    ``(0, 0) -> 0``): :func:`atan2_nonneg` of ``|y|, |x|`` mirrored into the quadrant, the
    same polynomial accuracy (XLA:CPU computes a general ``atan2`` with a scalar library call
    per element); other dtypes use ``jnp.arctan2``."""
    if jnp.result_type(y, x) != jnp.float32:
        return jnp.arctan2(y, x)
    a = atan2_nonneg(jnp.abs(y), jnp.abs(x))
    return jnp.copysign(jnp.where(jnp.signbit(x), math.pi - a, a), y)


def acos(x):
    """``arccos(clip(x, -1, 1))`` (rad) as :func:`atan2` of ``sqrt((1 - x)(1 + x))`` and ``x``
    (vectorised; XLA:CPU's ``arccos`` is a scalar library call per element)."""
    x = jnp.clip(x, -1.0, 1.0)
    return atan2(jnp.sqrt((1.0 - x) * (1.0 + x)), x)


def asin(x):
    """``arcsin(clip(x, -1, 1))`` (rad), as :func:`acos`."""
    x = jnp.clip(x, -1.0, 1.0)
    return atan2(x, jnp.sqrt((1.0 - x) * (1.0 + x)))


def pseudo_angle(y, x):
    """A key ``[-2, 2]`` that orders points ``(x, y)`` as ``atan2(y, x)`` does (strictly
    increasing in the angle; ``(0, 0) -> 0`` as ``atan2``): ``1 - x / (|x| + |y|)``, negated
    below the x axis. No transcendental function: for sorting by angle."""
    s = jnp.abs(x) + jnp.abs(y)
    k = 1.0 - x / jnp.where(s > 0.0, s, 1.0)
    return jnp.where(s > 0.0, jnp.where(jnp.signbit(y), -k, k), 0.0)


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
    angle = atan2_nonneg(ax * big_m - sx * m, sx * big_m + ax * m)
    return m * ay + 0.5 * (ax * sx - m * big_m) + 0.5 * r2 * angle


def disc_rect(r2, x0, x1, y0, y1):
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
    return disc_rect(r2, x0, x1, y0, y1)




def point_segment_distance2_c(x, a, b, eps: float = 1e-12):
    d = tuple(v - u for u, v in zip(a, b, strict=True))
    dd = dot_c(d, d)
    ok = dd > eps
    xa = tuple(u - v for u, v in zip(x, a, strict=True))
    t = jnp.where(ok, jnp.clip(dot_c(xa, d) / jnp.where(ok, dd, 1.0), 0.0, 1.0), 0.0)
    # x - (a + d t), as in the array form
    diff = tuple(x[i] - (a[i] + d[i] * t) for i in range(3))
    return dot_c(diff, diff)


def point_segment_distance2(x, a, b, eps: float = 1e-12):
    """Squared distance from points ``x`` to segments ``a -> b`` (all ``[..., 3]``) -> ``[...]``.

    Degenerate segments (``a == b``) give the point distance.
    """
    x, a, b = jnp.broadcast_arrays(x, a, b)
    return point_segment_distance2_c(comps(x), comps(a), comps(b), eps)


def segment_closest_c(p1, q1, p2, q2, eps: float = 1e-12):
    """The vector from the second segment's closest point to the first's (components; the
    clamped closest points of :func:`segment_distance2`)."""
    d1 = tuple(v - u for u, v in zip(p1, q1, strict=True))
    d2 = tuple(v - u for u, v in zip(p2, q2, strict=True))
    r = tuple(u - v for u, v in zip(p1, p2, strict=True))
    a = dot_c(d1, d1)
    e = dot_c(d2, d2)
    f = dot_c(d2, r)
    c = dot_c(d1, r)
    b = dot_c(d1, d2)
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
    return tuple((p1[i] + d1[i] * s) - (p2[i] + d2[i] * t) for i in range(3))


def segment_distance2_c(p1, q1, p2, q2, eps: float = 1e-12):
    diff = segment_closest_c(p1, q1, p2, q2, eps)
    return dot_c(diff, diff)


def segment_distance2(p1, q1, p2, q2, eps: float = 1e-12):
    """Squared distance between segments ``p1 -> q1`` and ``p2 -> q2`` (``[..., 3]``) -> ``[...]``.

    Ericson, *Real-Time Collision Detection*, 5.1.9 (clamped closest points), written
    branch-free: degenerate (point) segments and parallel segments are handled, every
    division is guarded, so the value is never NaN.
    """
    p1, q1, p2, q2 = jnp.broadcast_arrays(p1, q1, p2, q2)
    return segment_distance2_c(comps(p1), comps(q1), comps(p2), comps(q2), eps)


def segment_hits_box_c(a, b, h, eps: float = 1e-12):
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
    return segment_hits_box_c(comps(a), comps(b), comps(h), eps)



def box_sdf_order(p, h):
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
    h = comps(jnp.asarray(half_extents, a.dtype))
    return segment_box_distance_c(comps(a), comps(b), h, iterations)


def segment_box_distance_c(a, b, h, iterations: int = GOLDEN_ITERATIONS):
    g = (math.sqrt(5.0) - 1.0) / 2.0
    d = [b[i] - a[i] for i in range(3)]
    f = lambda t: box_sdf_order([a[i] + t * d[i] for i in range(3)], h)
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
    h = comps(jnp.asarray(half_extents, a.dtype))
    return segment_box_gap2_c(comps(a), comps(b), h, eps)


def segment_box_gap2_c(a, b, h, eps: float = 1e-12):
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


def convex_hull_2d(points) -> np.ndarray:
    """Counter-clockwise convex hull ``[H, 2]`` of ``[N, 2]`` points (NumPy; Andrew's monotone
    chain), for drawing."""
    pts = sorted({(float(x), float(y)) for x, y in np.round(points, 9)})
    if len(pts) <= 2:
        return np.array(pts).reshape(-1, 2)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])
