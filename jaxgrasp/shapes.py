"""Smooth primitives to grasp: :class:`Sphere`, :class:`Cylinder`, :class:`Capsule`,
:class:`Ellipsoid`.

Each is a registered JAX pytree implementing the whole :class:`~jaxgrasp.objects.GraspObject`
interface (inches, hand frame).  ``position`` is the shape's centre and ``rotation`` the
hand-from-object rotation, as for :class:`~jaxgrasp.objects.Box`; the axis of a cylinder or
capsule is the object-frame ``z`` (as MuJoCo's), ``height`` the length of its cylindrical part
(a capsule's is MuJoCo's ``2 * half-length``).

Signed distance, closest point and outward normal are exact (the ellipsoid's closest point is
the root of Eberly's one-dimensional equation in a float32-safe variable, solved by a few
geometric bisections and monotone Newton steps, unrolled).  So is a link segment's smallest
signed distance, except a cylinder's and the part of a segment inside an ellipsoid, where it is
a golden-section search (an ellipsoid's outside distance comes from the segment's nearest point,
found on the ellipsoid's shadow ellipse).  Sphere area (the surface area inside a virtual
sphere of radius ``R`` at ``c``):

* sphere: the exact cap area of two intersecting spheres;
* cylinder: the caps are disc-disc lenses (exact); the side is developable, so its area is
  ``∫ 2 r acos(...) dz``, the arc of each axial circle inside the ball, integrated by
  Gauss-Legendre after the substitution ``z = z_c + L sin(phi)`` that removes the square-root
  ends of the integrand;
* capsule: the same side band plus the two hemispheres, each a band of circles of latitude
  integrated the same way over the polar angle;
* ellipsoid: a product quadrature in polar coordinates around the contact on the unit sphere
  that the ellipsoid is the image of: per polar direction the boundary angle is a bracketed
  root (bisection, then one false-position step), the radial integral is Gauss-Legendre.

Contact planes (the paper's count of surface planes a sphere reaches into): a smooth surface
counts 1 when the sphere's reach is closer than its distance to the surface; a cylinder
counts each of its side, top and bottom that lies within reach (its rim gives 2).
``contact_margin`` is the distance on the surface from the contact to the nearest rim (only a
cylinder has rims), capped at :data:`MARGIN_CAP`.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.geometry import (
    acos,
    asin,
    atan2,
    point_segment_distance2_c,
    segment_distance2_c,
    sincos,
    vec_mat,
)
from jaxgrasp.objects import ObjectGeometry
from jaxgrasp.tracing import is_concrete, store_once

__all__ = [
    "Sphere",
    "Cylinder",
    "Capsule",
    "Ellipsoid",
    "ShapeQuery",
    "MARGIN_CAP",
    "BAND_NODES",
    "ELLIPSOID_DIRECTIONS",
    "ELLIPSOID_NODES",
]

#: ``contact_margin`` of a contact far from every rim (and of rimless shapes), in.
MARGIN_CAP = 10.0
#: Gauss-Legendre nodes of each band integral (cylinder side, capsule side and hemispheres).
BAND_NODES = 16
#: Polar directions (trapezoid rule) and radial Gauss-Legendre nodes of the ellipsoid area.
ELLIPSOID_DIRECTIONS = 16
ELLIPSOID_NODES = 8
_BISECTIONS = 6                 # ellipsoid area: boundary-angle bisection steps
_ROOT_GEOMETRIC = 7             # ellipsoid closest point: geometric bisections of the bracket,
_ROOT_NEWTON = 3                # then Newton steps on F^(-1/2) from its lower end
_SHADOW_GEOMETRIC = 4           # the same for a segment's shadow ellipse (2-D)
_SHADOW_NEWTON = 3
_GOLDEN = 18                    # golden-section steps (as the box: 0.618^18 = 1.7e-4 of the length)
_TINY = 1e-30

_GL_X, _GL_W = (np.asarray(v, np.float64) for v in np.polynomial.legendre.leggauss(BAND_NODES))
_EL_X, _EL_W = (np.asarray(v, np.float64)
                for v in np.polynomial.legendre.leggauss(ELLIPSOID_NODES))


class ShapeQuery(NamedTuple):
    """``sphere_query`` of ``F`` virtual spheres on a primitive (object frame, in).

    Attributes:
        p: ``[F, 3]`` sphere centres.
        u: ``[F, 3]`` distal directions (unit or zero).
        radius: ``[F]`` sphere radii.
        sdf: ``[F]`` signed distance of each centre (negative inside).
        normal: ``[F, 3]`` outward unit normal at each centre's closest surface point.
    """

    p: jax.Array
    u: jax.Array
    radius: jax.Array
    sdf: jax.Array
    normal: jax.Array


def _dtype():
    return jax.dtypes.canonicalize_dtype(jnp.float64)


def _unit(v, fallback):
    """``v / |v|`` along the last axis, ``fallback`` where ``|v|`` is (nearly) zero."""
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = n2 > 1e-24
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1.0)),
                     jnp.broadcast_to(jnp.asarray(fallback, v.dtype), v.shape))


def _stack(c):
    return jnp.stack(jnp.broadcast_arrays(*c), axis=-1)


# ----------------------------------------------------------------------------- validation


def _check_dims(cls: str, name: str, value, n: int | None) -> None:
    """ValueError unless concrete ``value`` is a finite positive scalar (``n`` None) or ``[n]``."""
    if not is_concrete(value):
        return
    a = np.asarray(value, np.float64)
    shape = "a scalar" if n is None else f"shape [{n}]"
    if (n is None and a.ndim != 0) or (n is not None and a.shape[-1:] != (n,)):
        raise ValueError(f"{cls} {name} must be {shape}, got shape {a.shape}.")
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{cls} {name} must be finite and > 0 (in), got {a}.")


def _check_pose(cls: str, position, rotation) -> None:
    if is_concrete(position):
        p = np.asarray(position, np.float64)
        if p.shape[-1:] != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"{cls} position must be a finite [3] point (in), got {p}.")
    if is_concrete(rotation):
        r = np.asarray(rotation, np.float64)
        if r.ndim < 2 or r.shape[-2:] != (3, 3) or not np.all(np.isfinite(r)):
            raise ValueError(f"{cls} rotation must be a finite [3, 3] matrix, got shape "
                             f"{r.shape}.")
        err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max()
        if err > 1e-4 or np.any(np.linalg.det(r) < 0):
            raise ValueError(f"{cls} rotation must be a proper rotation (orthonormal, "
                             f"det +1); max deviation from R^T R = I is {err:.3g}.")


# ----------------------------------------------------------------------------- shared formulas


def sphere_cap_area(r, d, big_r):
    """Area of the sphere of radius ``r`` inside a ball of radius ``big_r`` whose centre lies
    at distance ``d`` from the sphere's centre: ``pi r (R^2 - (r - d)^2) / d`` clipped to
    ``[0, 4 pi r^2]`` (exact; broadcasts; in^2)."""
    gap = jnp.abs(r - d)
    num = (big_r - gap) * (big_r + gap)
    area = math.pi * r * num / jnp.maximum(d, _TINY)
    return jnp.clip(jnp.where(num > 0.0, area, 0.0), 0.0, 4.0 * math.pi * r * r)


def disc_disc_area(a2, b, dist):
    """Area of the intersection of discs of radii ``sqrt(a2)`` and ``b`` whose centres lie
    ``dist`` apart (exact lens formula, branch-free; ``a2 <= 0``: 0; in^2)."""
    a2 = jnp.maximum(a2, 0.0)
    a = jnp.sqrt(a2)
    d = jnp.maximum(dist, 1e-12)
    b2 = b * b
    t1 = a2 * acos((d * d + a2 - b2) / jnp.maximum(2.0 * d * a, _TINY))
    t2 = b2 * acos((d * d + b2 - a2) / jnp.maximum(2.0 * d * b, _TINY))
    k = (-d + a + b) * (d + a - b) * (d - a + b) * (d + a + b)
    lens = t1 + t2 - 0.5 * jnp.sqrt(jnp.maximum(k, 0.0))
    small = jnp.minimum(a, b)
    full = math.pi * small * small
    return jnp.where(d + small <= jnp.maximum(a, b), full,
                     jnp.where(d >= a + b, 0.0, jnp.clip(lens, 0.0, full)))


def _band_area(ring, lo, hi, mid, half, rho_p, z_p, big_r2):
    """Area inside a ball of a band of coaxial circles (a surface of revolution).

    The band is ``t in [lo, hi]``; ``ring(t) -> (radius, height, ds/dt)`` of the circle at
    ``t``.  The circle of radius ``a`` at height ``z`` has an arc of length
    ``2 a acos((a^2 + rho_p^2 - s^2) / (2 a rho_p))`` inside the ball, ``s^2 = R^2 - (z -
    z_p)^2`` (``rho_p``, ``z_p``: the ball centre's axial distance and height).  Where
    ``|t - mid| > half`` no circle meets the ball; ``t = mid + half sin(phi)`` makes the
    integrand smooth at those ends, and the ``phi`` range is Gauss-Legendre integrated.
    """
    safe_half = jnp.maximum(half, _TINY)
    # per band, read by every node: stored once, not recomputed in each node's fusion
    p0, p1 = store_once((asin((lo - mid) / safe_half), asin((hi - mid) / safe_half)),
                        jnp.ravel(half)[0])
    x = jnp.asarray(_GL_X, p0.dtype)
    w = jnp.asarray(_GL_W, p0.dtype)
    c, hw = 0.5 * (p0 + p1), 0.5 * (p1 - p0)
    phi = c[..., None] + hw[..., None] * x
    sin_phi, cos_phi = sincos(phi)
    t = mid[..., None] + half[..., None] * sin_phi
    a, z, ds = ring(t)
    rp = rho_p[..., None]
    s2 = big_r2[..., None] - jnp.square(z - z_p[..., None])
    num = a * a + rp * rp - s2
    arc = 2.0 * a * acos(num / jnp.maximum(2.0 * a * rp, _TINY))
    f = arc * ds * half[..., None] * cos_phi
    area = hw * jnp.sum(w * f, axis=-1)
    return jnp.where((half > 0.0) & (p1 > p0), jnp.maximum(area, 0.0), 0.0)


def _side_area(r, h, rho, z, big_r):
    """Area of the side ``{rho = r, |z| <= h}`` inside balls at ``(rho, z)`` (axial distance,
    height), in^2."""
    gap = r - rho
    half = jnp.sqrt(jnp.maximum((big_r - jnp.abs(gap)) * (big_r + jnp.abs(gap)), 0.0))
    ring = lambda t: (jnp.full_like(t, r), t, jnp.ones_like(t))
    return _band_area(ring, -h, h, z, half, rho, z, big_r * big_r)


def _hemisphere_area(r, h, rho, z, big_r):
    """Area of the hemisphere ``|x - (0, 0, h)| = r, z >= h`` inside balls at ``(rho, z)``,
    in^2 (the band of latitudes ``alpha in [0, pi/2]`` around ``+z``)."""
    dz = z - h
    dist = jnp.sqrt(rho * rho + dz * dz)
    beta = atan2(rho, dz)                                   # polar angle of the ball centre
    gap = jnp.abs(r - dist)
    cos0 = (r * r + dist * dist - big_r * big_r) / jnp.maximum(2.0 * r * dist, _TINY)
    theta0 = jnp.where(dist > 1e-9, acos(cos0), jnp.where(big_r > r, math.pi, 0.0))
    theta0 = jnp.where(gap < big_r, theta0, 0.0)

    def ring(t):
        sin_t, cos_t = sincos(t)
        return r * sin_t, h + r * cos_t, jnp.full_like(t, r)

    zero = jnp.zeros_like(rho)
    return _band_area(ring, zero, zero + 0.5 * math.pi, beta, theta0, rho, z, big_r * big_r)


def _golden_min(f, iterations: int = _GOLDEN, unroll: bool | None = None):
    """Smallest value of a unimodal ``f(t)`` over ``t in [0, 1]`` (golden-section search plus
    both ends; ``f`` maps ``[...]`` parameters to ``[...]`` values, broadcasting a leading
    axis: the ends and the first two points are one call). The steps are a loop on a CPU and
    unrolled elsewhere (``unroll=None``; ``True``/``False`` forces either): a GPU runs the
    unrolled straight-line steps faster than a while loop's iterations, the CPU the loop's
    small body faster than the unrolled code."""
    g = (math.sqrt(5.0) - 1.0) / 2.0
    shape = jax.eval_shape(f, jnp.zeros(())).shape
    first = jnp.asarray([0.0, 1.0, 1.0 - g, g]).reshape((4,) + (1,) * len(shape))
    f0, f_end, f1, f2 = f(jnp.broadcast_to(first, (4, *shape)))
    lo, hi = jnp.zeros_like(f0), jnp.ones_like(f0)
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)

    def step(_, state):
        lo, hi, x1, x2, f1, f2 = state
        left = f1 < f2
        lo, hi = jnp.where(left, lo, x1), jnp.where(left, x2, hi)
        new = jnp.where(left, hi - g * (hi - lo), lo + g * (hi - lo))
        fn = f(new)
        x1, x2 = jnp.where(left, new, x2), jnp.where(left, x1, new)
        f1, f2 = jnp.where(left, fn, f2), jnp.where(left, f1, fn)
        return lo, hi, x1, x2, f1, f2

    def steps(unrolled):
        return lambda state: jax.lax.fori_loop(0, iterations, step, state,
                                               unroll=iterations if unrolled else 1)

    state = (lo, hi, x1, x2, f1, f2)
    if unroll is None:
        state = jax.lax.platform_dependent(state, cpu=steps(False), default=steps(True))
    else:
        state = steps(unroll)(state)
    _, _, _, _, f1, f2 = state
    return jnp.minimum(jnp.minimum(f1, f2), jnp.minimum(f0, f_end))


# ----------------------------------------------------------------------------- drawing


def _revolve(profile, n: int = 32):
    """Triangulated surface of revolution about ``z`` of a profile ``[(rho, z), ...]`` from the
    bottom up (``rho = 0``: a pole): ``(vertices [V, 3], faces)``, faces counter-clockwise
    seen from outside."""
    ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    verts, rings = [], []
    for rho, z in profile:
        start = len(verts)
        if rho == 0.0:
            verts.append([0.0, 0.0, z])
            rings.append([start] * n)
        else:
            verts.extend([rho * np.cos(a), rho * np.sin(a), z] for a in ang)
            rings.append(list(range(start, start + n)))
    faces = []
    for lo, up in zip(rings[:-1], rings[1:], strict=True):
        for j in range(n):
            k = (j + 1) % n
            quad = [lo[j], lo[k], up[k], up[j]]
            tri = [v for i, v in enumerate(quad) if v not in quad[:i]]
            if len(tri) == 4:
                faces += [[quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]]
            elif len(tri) == 3:
                faces.append(tri)
    return np.asarray(verts, float), faces


def _arc(r, z0, a0, a1, n):
    """Profile points of a circle of radius ``r`` about ``(0, z0)`` from polar angle ``a0`` to
    ``a1`` (measured from ``+z``)."""
    return [(abs(r * np.sin(a)) if abs(np.sin(a)) > 1e-12 else 0.0, z0 + r * np.cos(a))
            for a in np.linspace(a0, a1, n)]


# ----------------------------------------------------------------------------- the base


@functools.partial(jax.jit, static_argnums=1)
def _compiled(obj, method: str, *args):
    """``obj.method(*args)`` as one compiled program (eager calls of the point queries would
    dispatch their loops op by op)."""
    return getattr(obj, method)(*args)


class _Primitive:
    """The interface of :class:`~jaxgrasp.objects.GraspObject` from five object-frame
    functions of each shape: ``_sdf``, ``_closest`` (closest point, outward normal, signed
    distance), ``_area``, ``_planes`` and ``_margin`` (arrays ``[..., 3]``)."""

    _fields: tuple[str, ...] = ()
    kind = ""

    def _init_pose(self, position, rotation):
        if rotation is None:
            rotation = np.eye(3)
        _check_pose(type(self).__name__, position, rotation)
        self.position = jnp.asarray(position, _dtype())
        self.rotation = jnp.asarray(rotation, _dtype())

    # -- frames
    def to_local(self, points):
        """Object-frame coordinates ``R^T (x - c)`` of hand-frame points ``[..., 3]``."""
        return vec_mat(points - self.position, self.rotation)

    def to_hand(self, local):
        """Hand-frame coordinates ``R x + c`` of object-frame points ``[..., 3]``."""
        return vec_mat(local, self.rotation.T) + self.position

    # -- description
    @property
    def center(self) -> jax.Array:
        """``[3]`` the shape's centre (the torque reference of the metrics), in."""
        return self.position

    # -- point queries (each one compiled program; traced inline inside an outer jit)
    def signed_distance(self, points):
        """Exact signed distance ``[...]`` (in; negative inside) of points ``[..., 3]``."""
        return _compiled(self, "_signed_distance_impl", points)

    def closest_point(self, points):
        """Closest surface point ``[..., 3]`` (hand frame) of points ``[..., 3]``."""
        return _compiled(self, "_closest_point_impl", points)

    def surface_normal(self, points):
        """Unit outward normal ``[..., 3]`` (hand frame) at each point's closest surface
        point."""
        return _compiled(self, "_surface_normal_impl", points)

    def sphere_area(self, centers, radius):
        """Surface area (in^2) inside spheres at ``centers [..., 3]`` of ``radius`` (in)."""
        return _compiled(self, "_sphere_area_impl", centers, radius)

    def contact_planes(self, centers, radius, depth=0.0):
        """Surface planes ``[...]`` (float) that spheres reach ``depth`` into (module
        docstring)."""
        return _compiled(self, "_contact_planes_impl", centers, radius, depth)

    def fingertip_contacts(self, tips, radius, touch_tolerance=0.0):
        """``(points [F, 3], inward normals [F, 3], active [F])`` of fingertip spheres at
        ``tips [F, 3]``: the closest surface point, minus the outward normal there, and
        whether the signed distance is below ``radius + touch_tolerance`` (float32)."""
        return _compiled(self, "_fingertip_contacts_impl", tips, radius, touch_tolerance)

    def contact_margin(self, tips):
        """``[F]`` distance (in) on the surface from each fingertip's contact to the nearest
        rim, at most :data:`MARGIN_CAP`."""
        return _compiled(self, "_contact_margin_impl", tips)

    def _signed_distance_impl(self, points):
        """Exact signed distance ``[...]`` (in; negative inside) of points ``[..., 3]``."""
        return self._sdf(self.to_local(points))

    def _closest_point_impl(self, points):
        """Closest surface point ``[..., 3]`` (hand frame) of points ``[..., 3]``."""
        c, _, _ = self._closest(self.to_local(points))
        return self.to_hand(c)

    def _surface_normal_impl(self, points):
        """Unit outward normal ``[..., 3]`` (hand frame) at each point's closest surface
        point."""
        _, n, _ = self._closest(self.to_local(points))
        return vec_mat(n, self.rotation.T)

    def _sphere_area_impl(self, centers, radius):
        """Surface area (in^2) inside spheres at ``centers [..., 3]`` of ``radius`` (in)."""
        p = self.to_local(centers)
        r = jnp.broadcast_to(jnp.asarray(radius, p.dtype), p.shape[:-1])
        return self._area(p, r)

    def _contact_planes_impl(self, centers, radius, depth=0.0):
        """Surface planes ``[...]`` (float) that spheres reach ``depth`` into (module
        docstring)."""
        p = self.to_local(centers)
        r = jnp.broadcast_to(jnp.asarray(radius, p.dtype), p.shape[:-1])
        return self._planes(p, jnp.square(jnp.maximum(r - depth, 0.0)))

    def _fingertip_contacts_impl(self, tips, radius, touch_tolerance=0.0):
        """``(points [F, 3], inward normals [F, 3], active [F])`` of fingertip spheres at
        ``tips [F, 3]``: the closest surface point, minus the outward normal there, and
        whether the signed distance is below ``radius + touch_tolerance`` (float32)."""
        p = self.to_local(jnp.asarray(tips, jnp.float32))
        c, n, sdf = self._closest(p)
        rad = jnp.broadcast_to(jnp.asarray(radius, jnp.float32), sdf.shape)
        points = self.to_hand(c).astype(jnp.float32)
        normals = -vec_mat(n, self.rotation.T).astype(jnp.float32)
        return points, normals, sdf < rad + touch_tolerance

    def _contact_margin_impl(self, tips):
        """``[F]`` distance (in) on the surface from each fingertip's contact to the nearest
        rim, at most :data:`MARGIN_CAP`."""
        return jnp.minimum(self._margin(self.to_local(jnp.asarray(tips, jnp.float32))),
                           MARGIN_CAP).astype(jnp.float32)

    # -- the fitness's shared query
    def sphere_query(self, centres, directions, radius) -> ShapeQuery:
        """:class:`ShapeQuery` of spheres at ``centres`` (3-tuple of ``[F]``, hand frame) with
        distal ``directions`` (3-tuple of ``[F]``) and ``radius`` (``[]`` or ``[F]``)."""
        p = self.to_local(_stack(centres))
        u = vec_mat(_stack(directions), self.rotation)
        r = jnp.broadcast_to(jnp.asarray(radius, p.dtype), p.shape[:-1])
        _, n, sdf = self._closest(p)
        return ShapeQuery(p, u, r, sdf, n)

    def query_signed_distance(self, query: ShapeQuery):
        """``[F]`` signed distance of each sphere centre, in."""
        return query.sdf

    def query_surface_distance2(self, query: ShapeQuery):
        """``[F]`` squared distance from each centre to the surface, in^2."""
        return jnp.square(query.sdf)

    def query_planes_within(self, query: ShapeQuery, reach2):
        """``[F]`` surface planes closer than ``sqrt(reach2)`` to each centre (float)."""
        return self._planes(query.p, reach2)

    def query_sphere_area(self, query: ShapeQuery, radius, assume_thick=False):
        """``[]`` total surface area inside the spheres, in^2 (``assume_thick`` is a box
        promise, unused here)."""
        del radius, assume_thick
        return jnp.sum(self._area(query.p, query.radius))

    def query_normal_split(self, query: ShapeQuery):
        """``((u . n)^2, |u - (u . n) n|^2)``, each ``[F]``, of the distal directions against
        the outward normal at each centre's closest point."""
        un = jnp.sum(query.u * query.normal, axis=-1)
        un2 = un * un
        return un2, jnp.maximum(jnp.sum(query.u * query.u, axis=-1) - un2, 0.0)

    def segment_signed_distance_c(self, a, b, end_trim=None):
        """Smallest signed distance (in) of segments ``a -> b`` (hand frame, component form) to
        the shape; ``end_trim`` (in) shortens each segment at ``b``.  Exact for a sphere and a
        capsule; golden-section search of the (convex) signed distance along the segment for
        a cylinder (parameter error ``0.618^18 = 1.7e-4`` of the length, as the box's); an
        ellipsoid's is exact where the segment stays outside (:func:`ellipsoid_segment_nearest`),
        the golden-section search over the part inside it where it enters."""
        la, lb = self._local_segment(a, b, end_trim)
        return self._segment_sdf(la, lb)

    def segment_gap2_c(self, a, b, end_trim=None):
        """Squared outside distance (in^2, 0 when touching or inside) of segments ``a -> b``
        to the shape (:meth:`segment_signed_distance_c`)."""
        la, lb = self._local_segment(a, b, end_trim)
        return jnp.square(self._segment_gap(la, lb))

    def _local_segment(self, a, b, end_trim):
        a, b = _stack(a), _stack(b)
        if end_trim is not None:
            length = jnp.linalg.norm(b - a, axis=-1, keepdims=True)
            keep = jnp.maximum(1.0 - jnp.asarray(end_trim)[..., None]
                               / jnp.maximum(length, 1e-9), 0.0)
            b = a + keep * (b - a)
        return self.to_local(a), self.to_local(b)

    def _segment_sdf(self, a, b):
        return _golden_min(lambda t: self._sdf(a + t[..., None] * (b - a)))

    def _segment_gap(self, a, b):
        """Outside distance ``[...]`` (0 when touching or inside) of object-frame segments."""
        return jnp.maximum(self._segment_sdf(a, b), 0.0)

    def _planes(self, p, reach2):
        return (jnp.square(self._sdf(p)) < reach2).astype(p.dtype)

    def _margin(self, p):
        return jnp.full(p.shape[:-1], MARGIN_CAP, p.dtype)

    def _geometry(self, dims, local_verts, faces, label, volume):
        pos = np.asarray(self.position, float).reshape(3)
        rot = np.asarray(self.rotation, float).reshape(3, 3)
        verts = local_verts @ rot.T + pos
        return ObjectGeometry(self.kind, pos, rot, dims, verts, faces, label, volume=volume)

    def posed(self, position, rotation):
        """This shape at ``position [3]`` (in) and hand-from-object ``rotation [3, 3]``
        (unchecked, so it traces)."""
        obj = object.__new__(type(self))
        for f in self._fields:
            setattr(obj, f, getattr(self, f))
        obj.position = jnp.asarray(position, self.position.dtype)
        obj.rotation = jnp.asarray(rotation, self.rotation.dtype)
        return obj

    # -- pytree
    def tree_flatten(self):
        return tuple(getattr(self, f) for f in self._fields), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        for name, value in zip(cls._fields, children, strict=True):
            setattr(obj, name, value)
        return obj

    def __repr__(self) -> str:
        def fmt(x):
            try:
                return np.array2string(np.asarray(x), precision=4, separator=", ")
            except Exception:  # tracers
                return repr(x)

        return (f"{type(self).__name__}("
                + ", ".join(f"{f}={fmt(getattr(self, f))}" for f in self._fields) + ")")


# ----------------------------------------------------------------------------- sphere


@jax.tree_util.register_pytree_node_class
class Sphere(_Primitive):
    """A sphere.

    Args:
        radius: ``[]`` radius, in.
        position: ``[3]`` centre in the hand frame, in.

    Raises:
        ValueError: a zero, negative, NaN or infinite radius, or a non-finite position.
    """

    _fields = ("radius", "position", "rotation")
    kind = "sphere"

    def __init__(self, radius, position=(0.0, 0.0, 0.0), rotation=None):
        _check_dims("Sphere", "radius", radius, None)
        self.radius = jnp.asarray(radius, _dtype())
        self._init_pose(position, rotation)

    def torque_scale(self):
        """``[]`` the radius (the largest centre-surface distance), in (float32)."""
        return jnp.asarray(self.radius, jnp.float32)

    def geometry(self) -> ObjectGeometry:
        """:class:`~jaxgrasp.objects.ObjectGeometry` (a UV sphere of 32 x 15 quads)."""
        r = float(self.radius)
        verts, faces = _revolve(_arc(r, 0.0, np.pi, 0.0, 17))
        return self._geometry({"radius": r}, verts, faces, f"sphere r {r:.3g} in",
                              4.0 / 3.0 * np.pi * r**3)

    def _sdf(self, p):
        return jnp.linalg.norm(p, axis=-1) - self.radius

    def _closest(self, p):
        n = _unit(p, (0.0, 0.0, 1.0))
        return self.radius * n, n, self._sdf(p)

    def _area(self, p, big_r):
        return sphere_cap_area(self.radius, jnp.linalg.norm(p, axis=-1), big_r)

    def _segment_sdf(self, a, b):
        zero = jnp.zeros_like(a[..., 0])
        d2 = point_segment_distance2_c((zero, zero, zero), tuple(a[..., i] for i in range(3)),
                                       tuple(b[..., i] for i in range(3)))
        return jnp.sqrt(d2) - self.radius


# ----------------------------------------------------------------------------- cylinder


@jax.tree_util.register_pytree_node_class
class Cylinder(_Primitive):
    """A solid circular cylinder about the object-frame ``z`` axis, centred at ``position``.

    Args:
        radius: ``[]`` radius, in.
        height: ``[]`` full length along the axis, in.
        position: ``[3]`` centre in the hand frame, in.
        rotation: ``[3, 3]`` hand-from-object rotation (default identity).

    Raises:
        ValueError: a zero, negative, NaN or infinite dimension, or a bad pose.
    """

    _fields = ("radius", "height", "position", "rotation")
    kind = "cylinder"

    def __init__(self, radius, height, position=(0.0, 0.0, 0.0), rotation=None):
        _check_dims("Cylinder", "radius", radius, None)
        _check_dims("Cylinder", "height", height, None)
        self.radius = jnp.asarray(radius, _dtype())
        self.height = jnp.asarray(height, _dtype())
        self._init_pose(position, rotation)

    def torque_scale(self):
        """``[]`` the largest centre-surface distance ``sqrt(r^2 + (H/2)^2)``, in."""
        return jnp.hypot(self.radius, self.height / 2.0).astype(jnp.float32)

    def geometry(self) -> ObjectGeometry:
        """:class:`~jaxgrasp.objects.ObjectGeometry` (32 side quads, two fans)."""
        r, hh = float(self.radius), float(self.height)
        verts, faces = _revolve([(0.0, -hh / 2), (r, -hh / 2), (r, hh / 2), (0.0, hh / 2)])
        return self._geometry({"radius": r, "height": hh}, verts, faces,
                              f"cylinder r {r:.3g} h {hh:.3g} in", np.pi * r * r * hh)

    def _parts(self, p):
        rho = jnp.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)
        return rho, p[..., 2], self.height / 2.0

    def _sdf(self, p):
        rho, z, h = self._parts(p)
        qr, qz = rho - self.radius, jnp.abs(z) - h
        out = jnp.sqrt(jnp.square(jnp.maximum(qr, 0.0)) + jnp.square(jnp.maximum(qz, 0.0)))
        return out + jnp.minimum(jnp.maximum(qr, qz), 0.0)

    def _regions(self, p):
        rho, z, h = self._parts(p)
        r = self.radius
        qr, qz = rho - r, jnp.abs(z) - h
        inside = (qr <= 0.0) & (qz <= 0.0)
        side = jnp.where(inside, qr >= qz, (qr > 0.0) & (qz <= 0.0))   # on the side
        cap = jnp.where(inside, qr < qz, (qz > 0.0) & (qr <= 0.0))     # on a cap
        rho_c = jnp.where(side, r, jnp.minimum(rho, r))
        z_c = jnp.where(cap, jnp.sign(z) * h, jnp.clip(z, -h, h))
        z_c = jnp.where(cap & (z == 0.0), h, z_c)
        return rho, z, h, rho_c, z_c, side, cap

    def _closest(self, p):
        rho, z, h, rho_c, z_c, side, cap = self._regions(p)
        e = _unit(jnp.stack([p[..., 0], p[..., 1], jnp.zeros_like(z)], -1), (1.0, 0.0, 0.0))
        c = jnp.concatenate([e[..., :2] * rho_c[..., None], z_c[..., None]], -1)
        zs = jnp.where(z_c >= 0.0, 1.0, -1.0)
        face = jnp.where(side[..., None], e, jnp.stack([0.0 * z, 0.0 * z, zs], -1))
        diff = p - c
        d2 = jnp.sum(diff * diff, -1, keepdims=True)
        outside = (self._sdf(p) > 0.0)[..., None] & (d2 > 1e-24)
        n = jnp.where(outside, diff / jnp.sqrt(jnp.where(d2 > 0, d2, 1.0)), face)
        return c, n, self._sdf(p)

    def _area(self, p, big_r):
        rho, z, h = self._parts(p)
        r = self.radius
        area = _side_area(r, h, rho, z, big_r)
        for z0 in (h, -h):
            dz = z - z0
            area = area + disc_disc_area((big_r - jnp.abs(dz)) * (big_r + jnp.abs(dz)), r, rho)
        return area

    def _planes(self, p, reach2):
        rho, z, h = self._parts(p)
        r = self.radius
        out_r2 = jnp.square(jnp.maximum(rho - r, 0.0))
        side = jnp.square(rho - r) + jnp.square(jnp.maximum(jnp.abs(z) - h, 0.0))
        top = jnp.square(z - h) + out_r2
        bottom = jnp.square(z + h) + out_r2
        return sum((d2 < reach2).astype(p.dtype) for d2 in (side, top, bottom))

    def _margin(self, p):
        _, _, h, rho_c, z_c, side, _ = self._regions(p)
        return jnp.where(side, h - jnp.abs(z_c), self.radius - rho_c)


# ----------------------------------------------------------------------------- capsule


@jax.tree_util.register_pytree_node_class
class Capsule(_Primitive):
    """A capsule: the points within ``radius`` of the axis segment ``z in [-H/2, H/2]``.

    Args:
        radius: ``[]`` radius, in.
        height: ``[]`` length ``H`` of the cylindrical part (MuJoCo's ``2 * half-length``), in.
        position: ``[3]`` centre in the hand frame, in.
        rotation: ``[3, 3]`` hand-from-object rotation (default identity).

    Raises:
        ValueError: a zero, negative, NaN or infinite dimension, or a bad pose.
    """

    _fields = ("radius", "height", "position", "rotation")
    kind = "capsule"

    def __init__(self, radius, height, position=(0.0, 0.0, 0.0), rotation=None):
        _check_dims("Capsule", "radius", radius, None)
        _check_dims("Capsule", "height", height, None)
        self.radius = jnp.asarray(radius, _dtype())
        self.height = jnp.asarray(height, _dtype())
        self._init_pose(position, rotation)

    def torque_scale(self):
        """``[]`` the largest centre-surface distance ``H/2 + r``, in."""
        return (self.height / 2.0 + self.radius).astype(jnp.float32)

    def geometry(self) -> ObjectGeometry:
        """:class:`~jaxgrasp.objects.ObjectGeometry` (a side and two UV hemispheres)."""
        r, hh = float(self.radius), float(self.height)
        profile = _arc(r, -hh / 2, np.pi, np.pi / 2, 9) + _arc(r, hh / 2, np.pi / 2, 0.0, 9)
        verts, faces = _revolve(profile)
        return self._geometry({"radius": r, "height": hh}, verts, faces,
                              f"capsule r {r:.3g} h {hh:.3g} in",
                              np.pi * r * r * hh + 4.0 / 3.0 * np.pi * r**3)

    def _axis_point(self, p):
        h = self.height / 2.0
        z = jnp.clip(p[..., 2], -h, h)
        return jnp.stack([jnp.zeros_like(z), jnp.zeros_like(z), z], -1)

    def _sdf(self, p):
        return jnp.linalg.norm(p - self._axis_point(p), axis=-1) - self.radius

    def _closest(self, p):
        a = self._axis_point(p)
        n = _unit(p - a, (1.0, 0.0, 0.0))
        return a + self.radius * n, n, self._sdf(p)

    def _area(self, p, big_r):
        rho = jnp.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)
        z, h, r = p[..., 2], self.height / 2.0, self.radius
        return (_side_area(r, h, rho, z, big_r) + _hemisphere_area(r, h, rho, z, big_r)
                + _hemisphere_area(r, h, rho, -z, big_r))

    def _segment_sdf(self, a, b):
        h = self.height / 2.0
        zero = jnp.zeros_like(a[..., 0])
        d2 = segment_distance2_c(tuple(a[..., i] for i in range(3)),
                                 tuple(b[..., i] for i in range(3)),
                                 (zero, zero, zero - h), (zero, zero, zero + h))
        return jnp.sqrt(d2) - self.radius


# ----------------------------------------------------------------------------- ellipsoid


def _secular_root(k, c, geometric: int, newton: int):
    """Root ``s > 0`` of Eberly's ``F(s) = sum_i (k_i / (s + c_i))^2 = 1`` -> ``s [...]``.

    ``k``, ``c``: sequences of ``n`` components (arrays ``[...]`` or scalars), ``k_i >= 0``,
    ``c_i >= 0`` with ``c = 0`` on the smallest axis.  ``F`` is convex and decreasing and
    ``F^(-1/2)`` concave (Moré and Sorensen's secular equation), so a Newton step on
    ``F^(-1/2) - 1`` never passes the root from below.  The bracket ``[max_i (k_i - c_i), |k|]``
    (``F >= 1`` at the lower end: one term alone reaches 1) is first narrowed by ``geometric``
    bisections at its geometric mean (near the plane of the smallest axis the root can lie
    decades above the lower end), then ``newton`` steps climb from its lower end.  Unrolled,
    component-wise: one elementwise chain.  Where no root exists (``F(0+) < 1``: a point on
    the medial disc) ``s`` ends near 0.
    """
    def sq_terms(s):
        return [jnp.square(ki / jnp.maximum(s + ci, _TINY)) for ki, ci in zip(k, c, strict=True)]

    hi = jnp.sqrt(sum(ki * ki for ki in k))
    lo = jnp.minimum(jnp.maximum(functools.reduce(jnp.maximum, [ki - ci for ki, ci in
                                                                zip(k, c, strict=True)]),
                                 _TINY), hi)
    for _ in range(geometric):
        m = jnp.sqrt(lo) * jnp.sqrt(hi)
        above = sum(sq_terms(m)) > 1.0
        lo, hi = jnp.where(above, m, lo), jnp.where(above, hi, m)
    s = lo
    for _ in range(newton):
        q2 = sq_terms(s)
        f = sum(q2)
        df = sum(qi / jnp.maximum(s + ci, _TINY) for qi, ci in zip(q2, c, strict=True))
        s = jnp.clip(s + f * (jnp.sqrt(f) - 1.0) / jnp.maximum(df, _TINY), lo, hi)
    return s


def ellipsoid_closest(radii, y):
    """Closest point of the ellipsoid ``sum (x_i / a_i)^2 = 1`` to object-frame points.

    Eberly ("Distance from a point to an ellipse, an ellipsoid, or a hyperellipsoid"): with
    ``|y|`` in the first octant the closest point is ``x_i = a_i^2 y_i / (t + a_i^2)`` where
    ``t`` solves ``F(t) = sum (a_i y_i / (t + a_i^2))^2 = 1``, ``F`` decreasing.  In the
    variable ``s = t + a_min^2 > 0`` (float32-safe: no cancellation near ``-a_min^2``) the root
    is found by :func:`_secular_root` (:data:`_ROOT_GEOMETRIC` geometric bisections, then
    :data:`_ROOT_NEWTON` monotone Newton steps), to float32 resolution.  A point on the plane
    ``y_min = 0`` whose root lies at ``s = 0`` (inside, on the medial disc) takes ``x_min``
    from the surface equation.  ``radii [3]``, ``y [..., 3]`` -> ``(x [..., 3], outward normal
    [..., 3])``.
    """
    a = [radii[i] for i in range(3)]
    amin = jnp.min(radii)
    first = jnp.argmin(radii)
    onehot = [(first == i).astype(y.dtype) for i in range(3)]   # the smallest axis
    c = [ai * ai - amin * amin for ai in a]
    ay = [jnp.abs(y[..., i]) for i in range(3)]
    k = [ai * yi for ai, yi in zip(a, ay, strict=True)]
    s = _secular_root(k, c, _ROOT_GEOMETRIC, _ROOT_NEWTON)
    x = [ai * ai * yi / jnp.maximum(s + ci, _TINY) for ai, yi, ci in zip(a, ay, c, strict=True)]
    ymin = sum(oi * yi for oi, yi in zip(onehot, ay, strict=True))
    rest = sum((1.0 - oi) * jnp.square(xi / ai) for oi, xi, ai in zip(onehot, x, a, strict=True))
    rest0 = sum((1.0 - oi) * jnp.square(ki / jnp.maximum(ci, _TINY))
                for oi, ki, ci in zip(onehot, k, c, strict=True))
    from_surface = amin * jnp.sqrt(jnp.maximum(1.0 - rest, 0.0))
    direct = sum(oi * xi for oi, xi in zip(onehot, x, strict=True))
    x_min = jnp.where(ymin > 0.0, direct, jnp.where(rest0 > 1.0, 0.0, from_surface))
    x = jnp.stack([jnp.where(oi > 0, x_min, xi) for oi, xi in zip(onehot, x, strict=True)], -1)
    x = jnp.where(y < 0.0, -x, x)
    return x, _unit(x / (radii * radii), (0.0, 0.0, 1.0))


def ellipsoid_segment_nearest(radii, a, b):
    """Parameters of the ellipsoid ``sum (x_i / r_i)^2 = 1`` against segments ``a + t (b - a)``
    (object frame, ``a, b [..., 3]``): ``(t_ref [...], chord [...] bool, t0 [...], t1 [...])``.

    Where the segment's line meets the solid (``chord``: the quadratic ``|(a + t d) / r|^2 = 1``
    has roots ``t0 <= t1``), ``t_ref`` is the chord's midpoint.  Otherwise ``t_ref`` is the
    line's point nearest the ellipsoid, exactly: the distance of a line to a convex body is the
    distance of the line's projection ``q`` (a point) to the body's shadow on the plane normal
    to ``d = b - a``; the shadow of the ellipsoid is the ellipse ``y^T M^-1 y = 1``,
    ``M = E^T diag(r^2) E`` (``E``: an orthonormal basis of the plane), whose closest point to
    ``q`` is Eberly's 2-D root (:func:`_secular_root`, :data:`_SHADOW_GEOMETRIC` and
    :data:`_SHADOW_NEWTON` steps) in ``M``'s eigenbasis; the ellipsoid point above it (normal
    ``n`` in the plane: ``x = r^2 n / |r n|``) fixes ``t_ref = (x - a) . d / |d|^2``.  The
    distance along a line to a convex body is convex, so the segment's nearest point is at
    ``clip(t_ref, 0, 1)``.
    """
    r2 = radii * radii
    d = b - a
    dd = jnp.sum(d * d, -1)
    ok = dd > 1e-24
    # the chord: |(a + t d) / r|^2 = 1
    qa = jnp.sum(d * d / r2, -1)
    qb = jnp.sum(a * d / r2, -1)
    qc = jnp.sum(a * a / r2, -1) - 1.0
    safe_qa = jnp.where(qa > 0.0, qa, 1.0)
    disc = qb * qb - qa * qc
    mid = -qb / safe_qa
    half = jnp.sqrt(jnp.maximum(disc, 0.0)) / safe_qa
    chord = ok & (disc > 0.0)
    # the shadow ellipse in an orthonormal basis (e1, e2) of the plane normal to d
    dn = _unit(d, (0.0, 0.0, 1.0))
    helper = jnp.where(jnp.abs(dn[..., :1]) < 0.9, jnp.asarray([1.0, 0.0, 0.0], a.dtype),
                       jnp.asarray([0.0, 1.0, 0.0], a.dtype))
    e1 = _unit(jnp.cross(dn, helper), (1.0, 0.0, 0.0))
    e2 = jnp.cross(dn, e1)
    m11, m22 = jnp.sum(r2 * e1 * e1, -1), jnp.sum(r2 * e2 * e2, -1)
    m12 = jnp.sum(r2 * e1 * e2, -1)
    mean, dev = 0.5 * (m11 + m22), 0.5 * (m11 - m22)
    rad = jnp.sqrt(dev * dev + m12 * m12)
    l1, l2 = mean + rad, jnp.maximum(mean - rad, _TINY)       # major, minor eigenvalue
    v = _unit(jnp.stack([jnp.where(dev >= 0.0, rad + dev, m12),
                         jnp.where(dev >= 0.0, m12, rad - dev)], -1), (1.0, 0.0))
    v1, v2 = v[..., 0], v[..., 1]                             # major axis (e1, e2 coefficients)
    q1, q2 = jnp.sum(a * e1, -1), jnp.sum(a * e2, -1)
    z1, z2 = v1 * q1 + v2 * q2, v1 * q2 - v2 * q1            # q in the eigenbasis
    gap = l1 - l2
    s = _secular_root((jnp.sqrt(l1) * jnp.abs(z1), jnp.sqrt(l2) * jnp.abs(z2)), (gap, 0.0),
                      _SHADOW_GEOMETRIC, _SHADOW_NEWTON)
    m1 = z1 / jnp.maximum(s + gap, _TINY)                     # the shadow's normal, eigenbasis
    m2 = z2 / jnp.maximum(s, _TINY)
    n1, n2 = v1 * m1 - v2 * m2, v2 * m1 + v1 * m2
    n = _unit(n1[..., None] * e1 + n2[..., None] * e2, (1.0, 0.0, 0.0))
    x = r2 * n / jnp.sqrt(jnp.sum(r2 * n * n, -1, keepdims=True))
    t_line = jnp.sum((x - a) * d, -1) / jnp.where(ok, dd, 1.0)
    t_ref = jnp.where(ok, jnp.where(chord, mid, t_line), 0.0)
    return t_ref, chord, mid - half, mid + half


@jax.tree_util.register_pytree_node_class
class Ellipsoid(_Primitive):
    """A solid ellipsoid ``sum (x_i / a_i)^2 <= 1`` in the object frame.

    Args:
        radii: ``[3]`` semi-axes ``(a, b, c)`` along the object-frame axes, in.
        position: ``[3]`` centre in the hand frame, in.
        rotation: ``[3, 3]`` hand-from-object rotation (default identity).

    The closest point (:func:`ellipsoid_closest`) reaches float32 resolution (the tests
    bound the distance error by 5e-5 in).  The sphere area is a quadrature
    (:data:`ELLIPSOID_DIRECTIONS` x :data:`ELLIPSOID_NODES` nodes) over the part of the surface
    inside the sphere, assumed star-shaped around the contact (true while the sphere radius
    is below the smallest radius of curvature).

    Raises:
        ValueError: a zero, negative, NaN or infinite radius, or a bad pose.
    """

    _fields = ("radii", "position", "rotation")
    kind = "ellipsoid"

    def __init__(self, radii, position=(0.0, 0.0, 0.0), rotation=None):
        _check_dims("Ellipsoid", "radii", radii, 3)
        self.radii = jnp.asarray(radii, _dtype())
        self._init_pose(position, rotation)

    def torque_scale(self):
        """``[]`` the largest semi-axis, in."""
        return jnp.max(self.radii).astype(jnp.float32)

    def geometry(self) -> ObjectGeometry:
        """:class:`~jaxgrasp.objects.ObjectGeometry` (a scaled UV sphere)."""
        radii = np.asarray(self.radii, float).reshape(3)
        verts, faces = _revolve(_arc(1.0, 0.0, np.pi, 0.0, 17))
        label = "ellipsoid " + " x ".join(f"{v:.3g}" for v in radii) + " in (semi-axes)"
        return self._geometry({"radii": radii}, verts * radii, faces, label,
                              4.0 / 3.0 * np.pi * float(np.prod(radii)))

    def _sdf(self, p):
        _, _, sdf = self._closest(p)
        return sdf

    def _closest(self, p):
        x, n = ellipsoid_closest(self.radii, p)
        dist = jnp.linalg.norm(p - x, axis=-1)
        inside = jnp.sum(jnp.square(p / self.radii), -1) < 1.0
        return x, n, jnp.where(inside, -dist, dist)

    def _segment_end(self, a, b):
        """Signed distance ``[...]`` at each segment's point nearest the ellipsoid (the exact
        smallest signed distance unless the segment enters it) and the chord of
        :func:`ellipsoid_segment_nearest`."""
        t_ref, chord, t0, t1 = ellipsoid_segment_nearest(self.radii, a, b)
        t = jnp.clip(t_ref, 0.0, 1.0)
        return self._sdf(a + t[..., None] * (b - a)), chord, t0, t1

    def _segment_gap(self, a, b):
        sdf, _, _, _ = self._segment_end(a, b)
        return jnp.maximum(sdf, 0.0)

    def _segment_sdf(self, a, b):
        sdf, chord, t0, t1 = self._segment_end(a, b)
        lo, hi = jnp.maximum(t0, 0.0), jnp.minimum(t1, 1.0)
        enters = chord & (lo <= hi)
        lo, hi = jnp.where(enters, lo, 0.0), jnp.where(enters, hi, 0.0)
        deep = _golden_min(lambda u: self._sdf(
            a + (lo + u * (hi - lo))[..., None] * (b - a)))
        return jnp.where(enters, jnp.minimum(deep, sdf), sdf)

    def _area(self, p, big_r):
        a = self.radii
        x, _, sdf = self._closest(p)
        w0 = x / a                                              # the contact on the unit sphere
        helper = jnp.where(jnp.abs(w0[..., :1]) < 0.9, jnp.asarray([1.0, 0.0, 0.0], p.dtype),
                           jnp.asarray([0.0, 1.0, 0.0], p.dtype))
        e1 = _unit(jnp.cross(w0, helper), (1.0, 0.0, 0.0))
        e2 = jnp.cross(w0, e1)
        chord = (big_r + jnp.abs(sdf)) / (2.0 * jnp.min(a))
        g_hi = 2.0 * jnp.arcsin(jnp.clip(chord, 0.0, 1.0))     # no ball point beyond it
        psi = jnp.arange(ELLIPSOID_DIRECTIONS, dtype=p.dtype) * (2.0 * math.pi
                                                                 / ELLIPSOID_DIRECTIONS)
        dirs = (jnp.cos(psi)[:, None] * e1[..., None, :]
                + jnp.sin(psi)[:, None] * e2[..., None, :])     # [..., D, 3]
        # |a w - p|^2 - R^2 at w = cos(g) w0 + sin(g) dir as a quadratic in (cos g - 1, sin g):
        # small terms near the contact, so no cancellation (x = a w0 is the contact)
        ad = a * dirs
        r = x - p
        f0 = jnp.square(sdf) - jnp.square(big_r)
        rx2, xx = 2.0 * jnp.sum(r * x, -1)[..., None], jnp.sum(x * x, -1)[..., None]
        rd2 = 2.0 * jnp.sum(r[..., None, :] * ad, -1)          # [..., D]
        xd2 = 2.0 * jnp.sum(x[..., None, :] * ad, -1)
        dd = jnp.sum(ad * ad, -1)

        def f(c, s):                                            # cos g, sin g -> [..., D]
            cm1 = jnp.where(c > 0.0, -s * s / (1.0 + jnp.maximum(c, 0.0)), c - 1.0)
            return f0[..., None] + cm1 * (rx2 + cm1 * xx + s * xd2) + s * (rd2 + s * dd)

        # bisection of [0, g_hi]: after i steps the bracket is [lo, lo + h_i], h_i = g_hi / 2^i,
        # and its midpoint's (cos, sin) is lo's rotated by h_(i+1) (one angle per contact)
        shape = dd.shape
        lo = jnp.zeros(shape, p.dtype)
        c_lo, s_lo = jnp.ones(shape, p.dtype), jnp.zeros(shape, p.dtype)

        def turn(c, s, h):                                      # (cos, sin) of angle + h
            ch, sh = jnp.cos(h)[..., None], jnp.sin(h)[..., None]
            return c * ch - s * sh, s * ch + c * sh

        for i in range(_BISECTIONS):
            h = g_hi * 0.5 ** (i + 1)
            c_m, s_m = turn(c_lo, s_lo, h)
            inside = f(c_m, s_m) <= 0.0
            lo = jnp.where(inside, lo + h[..., None], lo)
            c_lo, s_lo = jnp.where(inside, c_m, c_lo), jnp.where(inside, s_m, s_lo)
        h = g_hi * 0.5 ** _BISECTIONS
        f_lo, f_hi = f(c_lo, s_lo), f(*turn(c_lo, s_lo, h))
        whole = f(*turn(1.0, 0.0, g_hi)) <= 0.0
        span = f_hi - f_lo
        g_max = lo + h[..., None] * jnp.clip(-f_lo / jnp.where(span > 0, span, 1.0), 0.0, 1.0)
        g_max = jnp.where(whole, g_hi[..., None], g_max)
        x_n = jnp.asarray(_EL_X, p.dtype)
        w_n = jnp.asarray(_EL_W, p.dtype)
        g = 0.5 * g_max[..., None] * (x_n + 1.0)               # [..., D, N]
        c, sn = jnp.cos(g), jnp.sin(g)
        # the area element |w / a| prod(a) sin(g) of the map w -> a w, with
        # |w / a|^2 = c^2 |w0 / a|^2 + 2 c s (w0 / a) . (dir / a) + s^2 |dir / a|^2
        wa, da = w0 / a, dirs / a
        ww = jnp.sum(wa * wa, -1)[..., None, None]
        wd2 = 2.0 * jnp.sum(wa[..., None, :] * da, -1)[..., None]
        dda = jnp.sum(da * da, -1)[..., None]
        stretch = jnp.sqrt(jnp.maximum(c * (c * ww + sn * wd2) + sn * sn * dda, 0.0))
        radial = 0.5 * g_max * jnp.sum(w_n * stretch * sn, -1)  # [..., D]
        area = jnp.prod(a) * jnp.sum(radial, -1) * (2.0 * math.pi / ELLIPSOID_DIRECTIONS)
        return jnp.where(jnp.abs(sdf) < big_r, area, 0.0)
