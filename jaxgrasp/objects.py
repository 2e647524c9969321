"""Objects to grasp: the interface every fitness term and rule uses, and the box.

The object interface (:class:`GraspObject`) is what a new object type implements.  Every
method works on one object (vmap over a batch); every object is a registered JAX pytree,
so that ``jit`` and ``vmap`` over objects work.  Lengths in inches, points in the hand
frame unless a name says otherwise.

Point queries (arrays ``[..., 3]``):
    ``signed_distance``, ``closest_point``, ``surface_normal`` (outward), ``sphere_area``
    (area of the surface inside spheres), ``contact_planes`` (distinct surface planes a
    sphere reaches into), ``fingertip_contacts`` (contact points and inward normals for the
    grasp metrics), ``contact_margin`` (how far inside its facet a contact lies).
Description:
    ``center`` (the torque reference of the metrics), ``torque_scale`` and ``geometry()``
    (an :class:`ObjectGeometry` that MuJoCo and matplotlib can draw).
The fitness's shared query (component form, see :mod:`jaxgrasp.geometry`):
    ``sphere_query(centres, directions, radius)`` computes once per genome what the terms and
    rules read about the ``F`` virtual spheres; ``query_signed_distance``,
    ``query_surface_distance2``, ``query_planes_within``, ``query_sphere_area`` and
    ``query_normal_split`` read it, and ``segment_gap2_c`` / ``segment_signed_distance_c``
    measure link segments against the object.  Each implementation chooses its own query
    type; the terms only pass it back.

Box conventions: ``Box.rotation`` is the hand-from-object rotation ``R`` and
``Box.position`` the box centre ``c`` in the hand frame, so a point ``x`` in the hand frame
has object-frame coordinates ``R^T (x - c)`` (see :func:`to_local`).  In the object frame the
box is ``[-h, h]`` with ``h = size / 2`` (half extents).  Faces are numbered ``k = 0..5`` as
``+x, -x, +y, -y, +z, -z`` of the object frame: face ``k`` lies on the plane
``x_a = s h_a`` with ``a = FACE_AXES[k]``, ``s = FACE_SIGNS[k]``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import tracing
from jaxgrasp.geometry import (
    comps,
    disc_rect,
    segment_box_distance_c,
    segment_box_gap2_c,
)
from jaxgrasp.tracing import is_concrete, static_value

__all__ = [
    "GraspObject",
    "ObjectGeometry",
    "Box",
    "BoxQuery",
    "stack_boxes",
    "to_local",
    "to_hand",
    "signed_distance",
    "closest_point",
    "surface_normal",
    "sphere_area",
    "contact_planes",
    "face_areas",
    "face_normals",
    "surface_area",
    "thick_box",
    "box_contacts",
    "box_face_margins",
    "FACE_AXES",
    "FACE_SIGNS",
]

FACE_AXES = np.array([0, 0, 1, 1, 2, 2])
FACE_SIGNS = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


class ObjectGeometry(NamedTuple):
    """What an object looks like, for pictures and physics (NumPy, float64, hand frame, in).

    Attributes:
        kind: the shape's name (``"box"``); physics maps it to a MuJoCo geom type.
        position: ``[3]`` the shape's origin (a box's centre).
        rotation: ``[3, 3]`` hand-from-object rotation.
        dims: the shape's dimensions by name (a box: ``size``, ``[3]`` full side lengths).
        vertices: ``[V, 3]`` surface vertices, for drawing.
        faces: polygons as vertex-index lists, counter-clockwise seen from outside.
        label: a one-line description (``"box 1 x 1 x 6 in"``).
        pieces: convex pieces for physics, each ``[V, 3]`` vertices (hand frame, in); empty
            for a primitive, which physics builds from ``kind`` and ``dims``.
        volume: the solid's volume, in^3 (physics gives it a mass from it).
        source: how to rebuild it, for result.json (a mesh: ``file`` and ``scale``).
    """

    kind: str
    position: np.ndarray
    rotation: np.ndarray
    dims: dict
    vertices: np.ndarray
    faces: list
    label: str
    pieces: tuple = ()
    volume: float | None = None
    source: dict | None = None


@runtime_checkable
class GraspObject(Protocol):
    """The interface of an object to grasp (see the module docstring); :class:`Box` is one."""

    @property
    def center(self) -> jax.Array: ...
    def torque_scale(self) -> jax.Array: ...
    def geometry(self) -> ObjectGeometry: ...
    def signed_distance(self, points: jax.Array) -> jax.Array: ...
    def closest_point(self, points: jax.Array) -> jax.Array: ...
    def surface_normal(self, points: jax.Array) -> jax.Array: ...
    def sphere_area(self, centers: jax.Array, radius) -> jax.Array: ...
    def contact_planes(self, centers: jax.Array, radius, depth=0.0) -> jax.Array: ...
    def fingertip_contacts(self, tips: jax.Array, radius, touch_tolerance=0.0): ...
    def contact_margin(self, tips: jax.Array) -> jax.Array: ...
    def sphere_query(self, centres, directions, radius) -> Any: ...
    def query_signed_distance(self, query) -> jax.Array: ...
    def query_surface_distance2(self, query) -> jax.Array: ...
    def query_planes_within(self, query, reach2) -> jax.Array: ...
    def query_sphere_area(self, query, radius, assume_thick=False) -> jax.Array: ...
    def query_normal_split(self, query) -> tuple[jax.Array, jax.Array]: ...
    def segment_gap2_c(self, a, b, end_trim=None) -> jax.Array: ...
    def segment_signed_distance_c(self, a, b, end_trim=None) -> jax.Array: ...
    def posed(self, position, rotation) -> GraspObject: ...


def _float_dtype():
    return jax.dtypes.canonicalize_dtype(jnp.float64)


class BoxQuery(NamedTuple):
    """:meth:`Box.sphere_query` of ``F`` virtual spheres (box frame, in; component form).

    Attributes:
        p: sphere centres, 3-tuple of ``[F]``.
        u: distal directions (unit or zero), 3-tuple of ``[F]``.
        radius: ``[F]`` sphere radii.
        gap: per axis ``a`` the ``[F, 2]`` signed distances ``s p_a - h_a`` to the planes of
            faces ``(+a, -a)`` (positive on the outer side).
        rect2: per axis ``a`` the ``[F, 2]`` squared distances to the face rectangles.
        sdf: ``[F]`` signed distance of each centre (negative inside).
    """

    p: tuple
    u: tuple
    radius: jax.Array
    gap: tuple
    rect2: tuple
    sdf: jax.Array


@jax.tree_util.register_pytree_node_class
class Box:
    """A rectangular box (cuboid) in any pose.

    Args:
        size: ``[3]`` full side lengths ``(lx, ly, lz)`` in the object frame, in.
        position: ``[3]`` box centre in the hand frame, in (default origin).
        rotation: ``[3, 3]`` hand-from-object rotation (default identity).

    Leading batch dimensions are allowed (``size [..., 3]`` etc.) so a batch of boxes can be
    passed to ``jax.vmap``; the geometry functions expect one box (vmap over the batch).
    Concrete values are validated; tracers (inside ``jit``/``vmap``) are not.

    Raises:
        ValueError: if ``size`` has a zero, negative, NaN or infinite entry, a field has
            the wrong shape, ``position`` is not finite, or ``rotation`` is not a proper
            rotation (orthonormal within 1e-4, determinant +1).
    """

    def __init__(self, size, position=(0.0, 0.0, 0.0), rotation=None):
        dtype = _float_dtype()
        if rotation is None:
            rotation = np.eye(3)
        fields = {"size": size, "position": position, "rotation": rotation}
        for name, value in fields.items():
            if is_concrete(value):
                _validate(name, np.asarray(value, dtype=np.float64))
        self.size = jnp.asarray(size, dtype=dtype)
        self.position = jnp.asarray(position, dtype=dtype)
        self.rotation = jnp.asarray(rotation, dtype=dtype)

    @property
    def half_extents(self) -> jax.Array:
        """``[3]`` half side lengths ``size / 2``, in."""
        return self.size / 2.0

    # -- description
    @property
    def center(self) -> jax.Array:
        """``[3]`` the box centre (the torque reference of the grasp metrics), in."""
        return self.position

    def torque_scale(self) -> jax.Array:
        """``[]`` the half-diagonal (largest centre-surface distance), in (float32)."""
        return jnp.linalg.norm(jnp.asarray(self.half_extents, jnp.float32))

    def geometry(self) -> ObjectGeometry:
        """:class:`ObjectGeometry` of one concrete box (8 corners, 6 quadrilaterals)."""
        size = np.asarray(self.size, float).reshape(3)
        pos = np.asarray(self.position, float).reshape(3)
        rot = np.asarray(self.rotation, float).reshape(3, 3)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                         dtype=float)
        corners = (signs * 0.5 * size) @ rot.T + pos
        # corner index = 4 * (sx > 0) + 2 * (sy > 0) + (sz > 0)
        faces = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4],
                 [1, 5, 7, 3]]
        label = "box " + " x ".join(f"{s:.3g}" for s in size) + " in"
        return ObjectGeometry("box", pos, rot, {"size": size}, corners, faces, label,
                              volume=float(np.prod(size)))

    # -- point queries
    def signed_distance(self, points: jax.Array) -> jax.Array:
        """See :func:`signed_distance`."""
        return signed_distance(self, points)

    def closest_point(self, points: jax.Array) -> jax.Array:
        """See :func:`closest_point`."""
        return closest_point(self, points)

    def surface_normal(self, points: jax.Array) -> jax.Array:
        """See :func:`surface_normal`."""
        return surface_normal(self, points)

    def sphere_area(self, centers: jax.Array, radius) -> jax.Array:
        """See :func:`sphere_area`."""
        return sphere_area(self, centers, radius)

    def contact_planes(self, centers: jax.Array, radius, depth=0.0) -> jax.Array:
        """See :func:`contact_planes`."""
        return contact_planes(self, centers, radius, depth)

    def fingertip_contacts(self, tips: jax.Array, radius, touch_tolerance=0.0):
        """See :func:`box_contacts`."""
        return box_contacts(self.position, self.rotation, self.half_extents, tips, radius,
                            touch_tolerance)

    def contact_margin(self, tips: jax.Array) -> jax.Array:
        """See :func:`box_face_margins`."""
        return box_face_margins(self.position, self.rotation, self.half_extents, tips)

    # -- the fitness's shared query (component form)
    def sphere_query(self, centres, directions, radius) -> BoxQuery:
        """:class:`BoxQuery` of spheres at ``centres`` (3-tuple of ``[F]``, hand frame) with
        distal ``directions`` (3-tuple of ``[F]``) and ``radius`` (``[]`` or ``[F]``)."""
        return _sphere_query(self, centres, directions, radius)

    def query_signed_distance(self, query: BoxQuery) -> jax.Array:
        """``[F]`` signed distance of each sphere centre, in."""
        return query.sdf

    def query_surface_distance2(self, query: BoxQuery) -> jax.Array:
        """``[F]`` squared distance from each centre to the surface (the nearest face
        rectangle), in^2."""
        return _min_rect2(query)

    def query_planes_within(self, query: BoxQuery, reach2) -> jax.Array:
        """``[F]`` number of faces whose rectangle lies closer than ``sqrt(reach2)`` to each
        centre (float counts, uncapped)."""
        count = 0.0
        for r in query.rect2:
            dtype = r.dtype
            count = count + ((r[..., 0] < reach2).astype(dtype)
                             + (r[..., 1] < reach2).astype(dtype))
        return count

    def query_sphere_area(self, query: BoxQuery, radius, assume_thick=False) -> jax.Array:
        """``[]`` total surface area inside the spheres, in^2.

        ``radius`` is the radius as configured (known at trace time or not).  For a
        :func:`thick_box` only the three near faces of each centre are computed (exact); with
        ``assume_thick`` (a Python bool) a box not known at trace time is promised thick and
        a broken promise gives NaN instead of a wrong area.
        """
        known = thick_box(self, radius)
        promised = static_value(assume_thick)
        if not (known or (promised is not None and bool(promised))):
            return jnp.sum(_face_areas_local(self.half_extents, jnp.stack(query.p, axis=-1),
                                             query.radius))
        area = _near_face_area(self, query.p, query.radius)
        if known:
            return area
        return jnp.where(jnp.min(self.size) / 2.0 >= jnp.max(query.radius), area, jnp.nan)

    def query_normal_split(self, query: BoxQuery) -> tuple[jax.Array, jax.Array]:
        """``(normal2, tangent2)``, each ``[F]``: ``(u . n)^2`` and ``|u - (u . n) n|^2`` of each
        distal direction ``u`` against the normal ``n`` of the face nearest its centre
        (smallest distance to the face rectangle; on exact ties the tied face with the
        largest ``(u . n)^2``)."""
        d2min = _min_rect2(query)
        u2 = tuple(jnp.square(v) for v in query.u)
        # faces +a and -a share (u . n)^2 = u_a^2 and |u - (u . n) n|^2 = u_b^2 + u_c^2, so the
        # tied face with the largest angle is the first axis (of those with a nearest face)
        # with the largest u_a^2: a running select, no argmax/gather
        best = un2 = ut2 = None
        for a in range(3):
            r = query.rect2[a]
            nearest = (r[..., 0] <= d2min) | (r[..., 1] <= d2min)          # ties: all of them
            normal2 = u2[a]                                                 # (u . n)^2
            tangent2 = u2[(a + 1) % 3] + u2[(a + 2) % 3]                    # |u - (u.n) n|^2
            val = jnp.where(nearest, normal2, -1.0)
            if best is None:
                best, un2, ut2 = val, normal2, tangent2
            else:
                better = val > best
                best = jnp.where(better, val, best)
                un2 = jnp.where(better, normal2, un2)
                ut2 = jnp.where(better, tangent2, ut2)
        return un2, ut2

    def segment_gap2_c(self, a, b, end_trim=None) -> jax.Array:
        """Exact squared distance (in^2, 0 when touching or inside) from segments ``a -> b``
        (hand frame, component form) to the box; ``end_trim`` (in, optional) shortens each
        segment by that length at its end ``b`` (never past ``a``)."""
        a, b = _local_segment(self, a, b, end_trim)
        return segment_box_gap2_c(a, b, comps(self.half_extents))

    def segment_signed_distance_c(self, a, b, end_trim=None) -> jax.Array:
        """Smallest signed distance (in, negative inside) of segments ``a -> b`` to the box,
        golden-section search (:func:`jaxgrasp.geometry.segment_box_distance`);
        ``end_trim`` as in :meth:`segment_gap2_c`."""
        a, b = _local_segment(self, a, b, end_trim)
        return segment_box_distance_c(a, b, comps(self.half_extents))

    def posed(self, position, rotation) -> Box:
        """This box at ``position [3]`` (in) and hand-from-object ``rotation [3, 3]``
        (unchecked, so it traces: a free wrist moves the object every evaluation)."""
        return Box._unchecked(self.size, jnp.asarray(position, self.position.dtype),
                              jnp.asarray(rotation, self.rotation.dtype))

    @classmethod
    def _unchecked(cls, size, position, rotation) -> Box:
        obj = object.__new__(cls)
        obj.size, obj.position, obj.rotation = size, position, rotation
        return obj

    def tree_flatten(self):
        return (self.size, self.position, self.rotation), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        obj.size, obj.position, obj.rotation = children
        return obj

    def __repr__(self) -> str:
        def fmt(x):
            try:
                return np.array2string(np.asarray(x), precision=4, separator=", ")
            except Exception:  # tracers
                return repr(x)

        return (f"Box(size={fmt(self.size)}, position={fmt(self.position)}, "
                f"rotation={fmt(self.rotation)})")


def _validate(name: str, a: np.ndarray) -> None:
    if name == "rotation":
        if a.ndim < 2 or a.shape[-2:] != (3, 3):
            raise ValueError(f"Box rotation must have shape [3, 3], got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("Box rotation must be finite")
        err = np.abs(np.swapaxes(a, -1, -2) @ a - np.eye(3)).max()
        if err > 1e-4:
            raise ValueError(
                f"Box rotation must be orthonormal (R^T R = I); max deviation {err:.3g}")
        if np.any(np.linalg.det(a) < 0):
            raise ValueError("Box rotation must be a proper rotation (det = +1), not a reflection")
        return
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(f"Box {name} must have shape [3], got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"Box {name} must be finite, got {a}")
    if name == "size" and np.any(a <= 0):
        raise ValueError(f"Box size must be > 0 in every dimension (full side lengths, in), "
                         f"got {a}")



def stack_boxes(boxes) -> Box:
    """Stack a sequence of boxes into one batched :class:`Box` (leading axis = box index)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *boxes)


def to_local(box: Box, points: jax.Array) -> jax.Array:
    """Object-frame coordinates ``R^T (x - c)`` of hand-frame points ``[..., 3]``."""
    d = points - box.position
    r = box.rotation
    # rows of R^T (x - c) as broadcast multiply-adds: no dot op (slow on XLA:CPU for 3 x 3)
    return d[..., 0:1] * r[..., 0, :] + d[..., 1:2] * r[..., 1, :] + d[..., 2:3] * r[..., 2, :]


def to_hand(box: Box, local: jax.Array) -> jax.Array:
    """Hand-frame coordinates ``R x + c`` of object-frame points ``[..., 3]``."""
    r = box.rotation
    return (local[..., 0:1] * r[..., :, 0] + local[..., 1:2] * r[..., :, 1]
            + local[..., 2:3] * r[..., :, 2]) + box.position


def _sdf_local(h: jax.Array, p: jax.Array) -> jax.Array:
    d = jnp.abs(p) - h
    outside2 = jnp.sum(jnp.square(jnp.maximum(d, 0.0)), axis=-1)
    outside = jnp.sqrt(outside2)  # value only; sqrt(0) = 0 is fine
    inside = jnp.minimum(jnp.max(d, axis=-1), 0.0)
    return outside + inside


def signed_distance(box: Box, points: jax.Array) -> jax.Array:
    """Exact signed distance ``[...]`` (in) from points ``[..., 3]`` to the box surface.

    Positive outside, negative inside (minus the depth below the nearest face), zero on
    the surface.
    """
    return _sdf_local(box.half_extents, to_local(box, points))


def _closest_local(h, p):
    clamped = jnp.clip(p, -h, h)
    d = jnp.abs(p) - h
    inside = jnp.all(d <= 0.0, axis=-1, keepdims=True)
    # inside: push the coordinate of the nearest face out to that face
    axis = jnp.argmax(d, axis=-1)
    onehot = jax.nn.one_hot(axis, 3, dtype=p.dtype)
    sign = jnp.where(p >= 0.0, 1.0, -1.0)
    projected = jnp.where(onehot > 0, sign * h, p)
    return jnp.where(inside, projected, clamped), onehot * sign, inside


def closest_point(box: Box, points: jax.Array) -> jax.Array:
    """Closest point ``[..., 3]`` of the box surface to each point, hand frame, in.

    Outside points are clamped onto the box; inside points are projected onto the nearest
    face (ties: the lowest axis index).
    """
    c, _, _ = _closest_local(box.half_extents, to_local(box, points))
    return to_hand(box, c)


def surface_normal(box: Box, points: jax.Array) -> jax.Array:
    """Unit outward normal ``[..., 3]`` (hand frame) at the closest surface point.

    Outside the box this is the gradient of :func:`signed_distance` (``(x - closest) / dist``;
    along an edge or corner region it is the diagonal between the faces); inside it is the
    normal of the nearest face.  Points exactly on the surface get the nearest face's normal.
    """
    h = box.half_extents
    p = to_local(box, points)
    c, face_n, inside = _closest_local(h, p)
    diff = p - c
    n2 = jnp.sum(diff * diff, axis=-1, keepdims=True)
    ok = n2 > 1e-30
    outward = diff / jnp.sqrt(jnp.where(ok, n2, 1.0))
    n_local = jnp.where(inside | ~ok, face_n, outward)
    return n_local @ box.rotation.T


def face_normals(box: Box) -> jax.Array:
    """``[6, 3]`` outward unit normals of faces ``+x, -x, +y, -y, +z, -z``, hand frame."""
    rt = jnp.repeat(box.rotation.T, 2, axis=0)
    return rt * jnp.asarray(FACE_SIGNS, rt.dtype)[:, None]


def surface_area(box: Box) -> jax.Array:
    """Total surface area ``2 (lx ly + ly lz + lz lx)`` of the box, in^2."""
    lx, ly, lz = box.size[..., 0], box.size[..., 1], box.size[..., 2]
    return 2.0 * (lx * ly + ly * lz + lz * lx)


_SIGNS2 = np.array([1.0, -1.0])  # the faces (+a, -a) of one axis a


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
    return disc_rect(rho2, -hb - pb, hb - pb, -hc - pc, hc - pc)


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



def thick_box(box: Box, radius) -> bool:
    """True when the box and radii are known at trace time and every half extent is at
    least every sphere radius (``radius`` in, scalar or ``[F]``).

    Then the face of axis ``a`` on the far side of a sphere centre lies at distance
    ``|p_a| + h_a >= R`` from it and holds no area, so :meth:`Box.query_sphere_area` computes
    only the three near faces (half of the six-face work, exact).  A box passed to a jitted
    function as an argument is a tracer: it gets the six-face form unless
    ``FitnessParams.thick_box`` promises thickness.
    """
    size, r = static_value(box.size), static_value(radius)
    return (size is not None and r is not None and size.ndim == 1
            and bool(np.min(size) / 2.0 >= np.max(r)))


def _near_face_area(box: Box, p, radius) -> jax.Array:
    """Sphere area of a :func:`thick_box`: near faces only, one scalar chain per finger
    (``p``: box-frame centres, 3-tuple of ``[F]``; ``radius [F]``), in^2.

    The per-finger operands pass :func:`jaxgrasp.tracing.barrier`.
    """
    size = static_value(box.size)
    h = ([float(v) / 2.0 for v in size] if size is not None
         else [box.half_extents[a] for a in range(3)])
    fingers = [([p[a][..., f] for a in range(3)], radius[..., f]) for f in range(p[0].shape[-1])]
    fingers = tracing.barrier(fingers)
    total = 0.0
    for pf, r in fingers:
        for a in range(3):
            b, c = (a + 1) % 3, (a + 2) % 3
            ad = jnp.abs(jnp.abs(pf[a]) - h[a])
            total = total + disc_rect((r - ad) * (r + ad), -h[b] - pf[b], h[b] - pf[b],
                                       -h[c] - pf[c], h[c] - pf[c])
    return total


def _sphere_query(box: Box, tips, dirs, radius) -> BoxQuery:
    h = comps(box.half_extents)
    # the centres and directions stored once, not re-run inside every consumer fusion
    p = tracing.store_once(_local_c(box, tips), box.size[0])
    u = tracing.store_once(_local_c(box, dirs, translate=False), box.size[0])
    radius = jnp.broadcast_to(jnp.asarray(radius, dtype=p[0].dtype), p[0].shape)
    d = tuple(jnp.abs(p[i]) - h[i] for i in range(3))
    out2 = tuple(jnp.square(jnp.maximum(v, 0.0)) for v in d)
    out2_sum = out2[0] + out2[1] + out2[2]
    gap = _axis_gaps(h, p)
    rect2 = tuple(jnp.square(gap[a]) + jnp.maximum(out2_sum - out2[a], 0.0)[..., None]
                  for a in range(3))
    sdf = jnp.sqrt(out2_sum) + jnp.minimum(jnp.maximum(jnp.maximum(d[0], d[1]), d[2]), 0.0)
    return BoxQuery(p, u, radius, gap, rect2, sdf)


def _min_rect2(query: BoxQuery) -> jax.Array:
    """``[F]`` distance^2 from each centre to the nearest face rectangle."""
    r = query.rect2
    return jnp.minimum(jnp.minimum(jnp.minimum(r[0][..., 0], r[0][..., 1]),
                                   jnp.minimum(r[1][..., 0], r[1][..., 1])),
                       jnp.minimum(r[2][..., 0], r[2][..., 1]))


def _local_segment(box: Box, s, e, end_trim):
    """Box-frame components of segments ``s -> e``, shortened by ``end_trim`` at ``e``."""
    a, b = _local_c(box, s), _local_c(box, e)
    if end_trim is not None:
        length = jnp.sqrt(sum(jnp.square(b[i] - a[i]) for i in range(3)))
        keep = jnp.maximum(1.0 - end_trim / jnp.maximum(length, 1e-9), 0.0)
        b = tuple(a[i] + keep * (b[i] - a[i]) for i in range(3))
    return a, b


def contact_planes(box: Box, centers: jax.Array, radius, depth=0.0) -> jax.Array:
    """Number of faces ``[...]`` (float) that spheres at ``centers [..., 3]`` reach into.

    A face counts when its rectangle lies closer than ``radius - depth`` to the centre
    (``depth = 0``: the sphere holds a positive area of it); ``radius`` (in) scalar or
    broadcastable to ``centers.shape[:-1]``.
    """
    c = comps(jnp.asarray(centers))
    q = _sphere_query(box, c, c, radius)
    reach2 = jnp.square(jnp.maximum(q.radius - depth, 0.0))
    return box.query_planes_within(q, reach2)


def box_contacts(
    box_center: jax.Array,
    box_rotation: jax.Array,
    half_extents: jax.Array,
    fingertips: jax.Array,
    fingertip_radius: jax.Array | float,
    touch_tolerance: float = 0.05,
):
    """Fingertip contacts on an oriented box given by its arrays.

    Args:
        box_center: ``[3]`` box centre, hand frame (in).
        box_rotation: ``[3, 3]`` hand-from-object rotation.
        half_extents: ``[3]`` half side lengths (in).
        fingertips: ``[F, 3]`` fingertip sphere centres, hand frame (in).
        fingertip_radius: ``[]`` or ``[F]`` fingertip radius (in).
        touch_tolerance: a fingertip touches when the signed distance of its centre to the box
            is below ``fingertip_radius + touch_tolerance`` (in); default 0.05 in.

    Returns:
        ``points [F, 3]``: closest point on the box surface to each fingertip centre (hand
        frame); ``normals [F, 3]``: unit normals pointing INTO the object (outside the box:
        from the fingertip centre towards the closest point, so edges and corners blend
        continuously; inside or on the surface: minus the nearest face normal);
        ``active [F] bool``.
    """
    c = jnp.asarray(box_center, jnp.float32)
    R = jnp.asarray(box_rotation, jnp.float32)
    he = jnp.asarray(half_extents, jnp.float32)
    p = jnp.asarray(fingertips, jnp.float32)
    q = (p - c) @ R  # local coordinates, [F, 3]
    clamped = jnp.clip(q, -he, he)
    d = q - clamped
    d2 = jnp.sum(d * d, axis=-1)
    outside = d2 > 1e-12
    dist_out = jnp.sqrt(jnp.where(outside, d2, 1.0))
    # Nearest face (used inside, on the surface, and as the fallback direction).
    gap = he - jnp.abs(q)  # [F, 3], >= 0 inside
    face = jnp.argmin(gap, axis=-1)
    sgn = jnp.where(q >= 0.0, 1.0, -1.0)
    onehot = jax.nn.one_hot(face, 3, dtype=jnp.float32)
    face_n = onehot * sgn  # outward face normal, local
    surf_in = jnp.where(onehot > 0, sgn * he, q)
    n_out = jnp.where(outside[:, None], d / dist_out[:, None], face_n)
    local_pt = jnp.where(outside[:, None], clamped, surf_in)
    sdist = jnp.where(outside, dist_out, -jnp.min(gap, axis=-1))
    points = local_pt @ R.T + c
    normals = -(n_out @ R.T)
    rad = jnp.broadcast_to(jnp.asarray(fingertip_radius, jnp.float32), sdist.shape)
    active = sdist < rad + touch_tolerance
    return points, normals, active


def box_face_margins(box_center: jax.Array, box_rotation: jax.Array, half_extents: jax.Array,
                 fingertips: jax.Array) -> jax.Array:
    """How far inside its face each fingertip's contact point lies: ``[F]`` (in, >= 0).

    The contact face of a fingertip centre is the face it is most outside of (local axis
    ``a`` with the largest ``|p_a| - h_a``; for a centre inside the box, the nearest face);
    the margin is the distance of the closest box point to that face's boundary,
    ``min_{b != a} (h_b - |clip(p_b)|)``: 0 on an edge or corner, ``min(h_b)`` at the face
    centre.  ``box_center [3]``, ``box_rotation [3, 3]`` (hand-from-object),
    ``half_extents [3]``, ``fingertips [F, 3]`` (hand frame, in).
    """
    c = jnp.asarray(box_center, jnp.float32)
    R = jnp.asarray(box_rotation, jnp.float32)
    h = jnp.asarray(half_extents, jnp.float32)
    p = (jnp.asarray(fingertips, jnp.float32) - c) @ R                   # [F, 3] local
    out = jnp.abs(p) - h                                                # [F, 3]
    inner = h - jnp.minimum(jnp.abs(p), h)                              # [F, 3] >= 0
    m = []
    for a in range(3):
        b, c2 = (a + 1) % 3, (a + 2) % 3
        m.append(jnp.minimum(inner[:, b], inner[:, c2]))
    m = jnp.stack(m, axis=-1)                                           # [F, 3]
    # face axis: the largest ``out`` (first one on ties), a running select (no argmax)
    best, margin = out[:, 0], m[:, 0]
    for a in (1, 2):
        better = out[:, a] > best
        best = jnp.where(better, out[:, a], best)
        margin = jnp.where(better, m[:, a], margin)
    return margin
