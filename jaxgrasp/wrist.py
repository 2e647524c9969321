"""A free wrist: the palm's pose relative to the object, searched with the joints.

The paper's genome is a tree whose root is the hand; its fixed placement puts the object at a
given pose in the hand frame.  A free wrist adds six genes under that root, the hand's pose
``W = (R(r), t)`` in the frame the object is given in: ``t [3]`` the hand frame's origin (in)
and ``r [3]`` a rotation vector (rad; ``R(r)`` rotates by ``|r|`` about ``r / |r|``).  The
object seen from the hand is then ``W^-1`` applied to its given pose
(:func:`object_in_hand`), and every term and rule reads it as usual.

Why a rotation vector: it covers every orientation within the box ``[-pi, pi]^3``; the map is
smooth and locally one-to-one everywhere inside it (its only singular set is ``|r| = 2 pi``,
outside the box), so a small mutation is always a small rotation and there is no gimbal
lock for the search to get stuck in.  Reflection at the box faces keeps genes bounded.

Seeds (:func:`seed_wrists`): as DexGraspNet and BODex seed theirs, each initial pose puts the
palm outside the object facing a surface point: a point drawn on the object's surface (area-
weighted over its faces), the hand's approach axis (finger bases towards the reach centre)
turned onto the inward normal there within a cone of jitter, a random roll about it, and the
reach centre placed ``standoff`` inside the surface.

Units: inches and radians.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["WristBounds", "rotvec_matrix", "matrix_rotvec", "object_in_hand", "posed",
           "wrist_bounds", "approach_axis", "seed_wrists", "palm_points", "palm_clear_rule"]


class WristBounds(NamedTuple):
    """Bounds of the six wrist genes ``(t_x, t_y, t_z, r_x, r_y, r_z)``: ``lower [6]``,
    ``upper [6]`` (in, rad)."""

    lower: np.ndarray
    upper: np.ndarray


def rotvec_matrix(r: jax.Array) -> jax.Array:
    """``[3, 3]`` rotation of the rotation vector ``r [3]`` (rad), smooth at ``r = 0``."""
    theta2 = jnp.sum(r * r)
    small = theta2 < 1e-12
    t2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(t2)
    # sin(t)/t and (1 - cos t)/t^2, with their Taylor series near 0
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / t2)
    x, y, z = r[0], r[1], r[2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]),
                   jnp.stack([-y, x, zero])])
    return jnp.eye(3, dtype=r.dtype) + a * k + b * (k @ k)


def matrix_rotvec(m) -> np.ndarray:
    """``[3]`` the rotation vector (rad, ``|r| <= pi``) of a rotation matrix (NumPy, float64)."""
    m = np.asarray(m, np.float64)
    cos = np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    if theta < 1e-9:
        return np.zeros(3)
    if np.pi - theta < 1e-6:  # near a half turn: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(m) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        axis[(i + 1) % 3] = np.copysign(axis[(i + 1) % 3], m[i, (i + 1) % 3])
        axis[(i + 2) % 3] = np.copysign(axis[(i + 2) % 3], m[i, (i + 2) % 3])
        return axis / np.linalg.norm(axis) * theta
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return w / (2.0 * np.sin(theta)) * theta


def posed(obj, position, rotation):
    """``obj`` moved to ``position [3]`` (in) and hand-from-object ``rotation [3, 3]``: the
    object's own :meth:`posed` (every jaxgrasp object has one)."""
    return obj.posed(position, rotation)


def object_in_hand(obj, wrist: jax.Array):
    """The object seen from a hand at pose ``wrist [6]`` ``(t, r)``: position
    ``R^T (p - t)`` and rotation ``R^T R_obj`` (jit/vmap-able); ``(p, R_obj)`` is the object's
    ``pose()`` (a mesh: its file origin and rotation) or its ``position`` and ``rotation``."""
    rot = rotvec_matrix(wrist[3:6])
    position, rotation = obj.pose() if hasattr(obj, "pose") else (obj.position, obj.rotation)
    p = position - wrist[0:3]
    # R^T p and R^T R_obj as multiply-adds (no 3 x 3 dot, slow on XLA:CPU under vmap)
    new_p = rot[0] * p[0] + rot[1] * p[1] + rot[2] * p[2]
    new_r = (rot[0][:, None] * rotation[0][None, :] + rot[1][:, None] * rotation[1][None, :]
             + rot[2][:, None] * rotation[2][None, :])
    return posed(obj, new_p, new_r)


def approach_axis(hand) -> tuple[np.ndarray, np.ndarray]:
    """``(axis [3], reach [3])``: the unit direction from the finger bases' centroid to the
    hand's reach centre (:func:`jaxgrasp.placement.reach_center`), and that centre (in)."""
    from jaxgrasp.placement import reach_center

    reach = reach_center(hand)
    axis = reach - np.asarray(hand.base_positions, np.float64).mean(axis=0)
    n = np.linalg.norm(axis)
    return (axis / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])), reach


def wrist_bounds(hand, geometry, margin: float | None = None) -> WristBounds:
    """Bounds of the wrist genes: the hand frame's origin within the object's bounding box
    (its drawn vertices, in) grown by twice the distance from the hand frame's origin to its
    reach centre plus a fingertip radius (plus ``margin``, in), the orientation genes in
    ``[-pi, pi]^3``."""
    from jaxgrasp.hands import fingertip_radii

    verts = np.asarray(geometry.vertices, np.float64)
    _, reach = approach_axis(hand)
    grow = 2.0 * np.linalg.norm(reach) + float(np.max(np.asarray(fingertip_radii(hand))))
    if margin is not None:
        grow += margin
    lo = np.concatenate([verts.min(axis=0) - grow, np.full(3, -np.pi)])
    hi = np.concatenate([verts.max(axis=0) + grow, np.full(3, np.pi)])
    return WristBounds(lo, hi)


def _surface_samples(geometry, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points (area-weighted) on the object's drawn faces and their outward normals."""
    verts = np.asarray(geometry.vertices, np.float64)
    tris = [(f[0], f[i], f[i + 1]) for f in geometry.faces for i in range(1, len(f) - 1)]
    tris = np.asarray(tris, np.int64)
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    pick = rng.choice(len(tris), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    points = a[pick] + u[:, None] * (b[pick] - a[pick]) + v[:, None] * (c[pick] - a[pick])
    normals = cross[pick] / np.maximum(area[pick], 1e-30)[:, None]
    return points, normals


def _rotation_onto(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit ``u`` onto unit ``v``."""
    w = np.cross(u, v)
    s, c = np.linalg.norm(w), float(np.dot(u, v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        p = np.eye(3)[int(np.argmin(np.abs(u)))]
        w = np.cross(u, p)
        w /= np.linalg.norm(w)
        return 2.0 * np.outer(w, w) - np.eye(3)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / s
    theta = np.arctan2(s, c)
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * (k @ k)


def seed_wrists(hand, geometry, n: int, seed: int = 0, cone_deg: float = 20.0,
                standoff: float | None = None) -> np.ndarray:
    """``[n, 6]`` initial wrist genes around the object (see the module docstring).

    ``standoff`` (in): how deep inside the surface the reach centre goes (default a fingertip
    radius: the fingertips close on the surface around the approach point).
    """
    from jaxgrasp.hands import fingertip_radii

    rng = np.random.default_rng(seed)
    axis, reach = approach_axis(hand)
    depth = float(np.max(np.asarray(fingertip_radii(hand)))) if standoff is None else standoff
    points, normals = _surface_samples(geometry, n, rng)
    out = np.empty((n, 6))
    cone = np.deg2rad(cone_deg)
    for i in range(n):
        # jitter the inward normal within the cone, then a random roll about it
        d = -normals[i]
        tilt = _rotation_onto(np.array([0.0, 0.0, 1.0]), d)
        phi, th = rng.uniform(0, 2 * np.pi), cone * np.sqrt(rng.random())
        local = np.array([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)])
        d = tilt @ local
        rot = _rotation_onto(axis, d)
        roll = rng.uniform(-np.pi, np.pi)
        k = np.array([[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]])
        rot = (np.eye(3) + np.sin(roll) * k + (1 - np.cos(roll)) * (k @ k)) @ rot
        target = points[i] - normals[i] * depth
        out[i, :3] = target - rot @ reach
        out[i, 3:] = matrix_rotvec(rot)
    return out


def palm_points(hand, spacing: float = 0.25) -> np.ndarray:
    """``[M, 3]`` points on the palm's surface (hand frame, in) for the ``palm_clear`` rule.

    A bounded palm solid gives its corners (every three of its planes meeting inside it), its
    edge midpoints and a grid of ``spacing`` on each face; an unbounded one (the Salisbury
    hand's half-space) gives a grid of ``spacing`` on its bounding plane, over the disc around
    the finger bases that reaches one fingertip radius past the farthest base.
    """
    from itertools import combinations

    from jaxgrasp.hands import fingertip_radii
    from jaxgrasp.placement import palm_clearance

    planes = np.asarray(hand.palm_planes, np.float64)
    bases = np.asarray(hand.base_positions, np.float64)
    out = []
    for solid in planes:
        rows = solid[np.linalg.norm(solid[:, :3], axis=1) > 0]
        corners = []
        for i, j, k in combinations(range(len(rows)), 3):
            a = rows[[i, j, k], :3]
            if abs(np.linalg.det(a)) < 1e-9:
                continue
            x = np.linalg.solve(a, rows[[i, j, k], 3])
            if np.all(rows[:, :3] @ x - rows[:, 3] <= 1e-7):
                corners.append(x)
        if len(corners) >= 4:  # bounded: corners, edge midpoints, face grids
            corners = np.unique(np.round(np.asarray(corners), 9), axis=0)
            pts = [corners]
            for n_d in rows:
                on = corners[np.abs(corners @ n_d[:3] - n_d[3]) < 1e-7]
                if len(on) < 3:
                    continue
                lo, hi = on.min(axis=0), on.max(axis=0)
                axes = [np.linspace(lo[c], hi[c], max(2, int(np.ceil((hi[c] - lo[c]) / spacing))
                                                   + 1)) for c in range(3)]
                grid = np.stack(np.meshgrid(*axes), -1).reshape(-1, 3)
                grid = grid - np.outer(grid @ n_d[:3] - n_d[3], n_d[:3])  # onto the face
                inside = np.all(rows[:, :3] @ grid.T - rows[:, 3:4] <= 1e-6, axis=0)
                pts.append(grid[inside])
            out.append(np.concatenate(pts))
        elif len(rows) == 1:  # a half-space: a disc of the plane around the finger bases
            n, d = rows[0, :3], rows[0, 3]
            centre = bases.mean(axis=0)
            centre = centre - (centre @ n - d) * n
            radius = (np.max(np.linalg.norm(bases - centre, axis=1))
                      + float(np.max(np.asarray(fingertip_radii(hand)))))
            u = np.cross(n, np.eye(3)[int(np.argmin(np.abs(n)))])
            u /= np.linalg.norm(u)
            v = np.cross(n, u)
            s = np.arange(-radius, radius + 1e-9, spacing)
            a, b = np.meshgrid(s, s)
            keep = a ** 2 + b ** 2 <= radius ** 2
            out.append(centre + a[keep][:, None] * u + b[keep][:, None] * v)
    if not out:
        return np.zeros((0, 3))
    pts = np.concatenate(out)
    # keep the points on the palm's outer surface (not buried inside another palm solid)
    return pts[palm_clearance(hand, pts) >= -1e-6]


def palm_clear_rule(hand):
    """The rule ``palm_clear(ctx) -> bool``: every point of :func:`palm_points` is outside the
    object (signed distance >= 0): the palm does not enter it."""
    points = palm_points(hand)

    def palm_clear(ctx):
        if points.shape[0] == 0:
            return jnp.bool_(True)
        pts = jnp.asarray(points, jnp.float32)
        return jnp.all(ctx.obj.signed_distance(pts) >= 0.0)

    return palm_clear
