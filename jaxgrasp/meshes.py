"""Triangle meshes to grasp: :func:`load_mesh` and the :class:`Mesh` object.

A mesh file (OBJ, STL, PLY; metres unless ``unit="in"``) is read with trimesh, scaled to
inches and placed in the hand frame once, at load time.  The search reads two precomputed
tables (both jit/vmap friendly, fixed shapes padded to buckets: see **Buckets** below):

* a **cell table**: a uniform grid of cubic cells over the bounding box grown by
  ``max_radius``; each cell lists the (at most ``K``, padded) triangles that lie within
  ``max_radius`` of some point of the cell.  A sphere of radius ``R <= max_radius`` centred
  in a cell meets only those triangles, so the surface area inside it is the exact sum over
  them of the area of the disc ``sqrt(R^2 - d^2)`` (``d``: distance to the triangle's plane)
  clipped to the triangle (the signed-area decomposition of disc ∩ polygon over the edges),
  and the distance to the surface, the closest point and the nearest triangle's normal are
  exact too;
* a **signed-distance grid** (float32, trilinear, spacing ``grid_step``) over the table's
  region: distances from the cell lists (exact at the grid points within ``max_radius`` of
  the surface, saturated at ``max_radius`` beyond), signs from the generalised winding
  number of all triangles
  (inside where it is at least 1/2, so open and multi-piece meshes work).  It gives the
  sign of the signed distance, the (saturated) value farther than ``max_radius`` from the
  surface, and
  the link-segment distances (:meth:`Mesh.segment_signed_distance_c`: two rounds of
  samples along the segment), whose error is the grid's interpolation error
  (``tests/test_meshes.py`` states and checks its bound).

A cell that would list more than ``max_listed`` triangles keeps the nearest and warns: its
areas may then be short.  The cost of a query grows with ``K`` (the largest list), which is
set by the densest part of the mesh.

**Buckets.**  The tables' shapes are padded to buckets, and every per-mesh number the queries
use (table origins, spacings, real dims, the load pose: :class:`MeshLayout`) is an array
leaf, so two meshes whose tables fall in the same buckets trace to the same program, and
the persistent compilation cache compiles it once (a data set of many meshes).  The
triangles ``T + 1``, the cells ``C`` and each signed-distance grid axis are padded to the
next power of two (they only size the tables a query gathers from); the list width ``K`` to
the next multiple of 8 (every query's cost grows with it).  Padding is never read and
changes no result: cell and grid indices are clipped to the real dims, padding triangles
and list entries are the far-away padding triangle.

Contact planes on a mesh: the triangles closer than the reach are grouped by normal with a
fixed greedy pass, nearest triangle first: a triangle whose normal is within
:data:`PLANE_ANGLE_DEG` of a group's first triangle belongs to it; at most 3 groups.  A
tessellated curved patch (normals spread less than the angle) counts 1, a box edge 2, a
corner 3.  ``contact_margin``: the distance from the contact to the nearest sharp edge
(dihedral angle above :data:`PLANE_ANGLE_DEG`, or an open boundary) among the listed
triangles, capped at :data:`jaxgrasp.shapes.MARGIN_CAP`.

Collision pieces for physics: an OBJ with several ``o``/``g`` groups (V-HACD or CoACD
output) keeps each group as a convex piece; a single mesh that is convex is its own piece; a
non-convex one is split by CoACD when the ``coacd`` package is importable, else its convex
hull is used (with a warning).
"""

from __future__ import annotations

import functools
import math
import os
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.geometry import atan2, vec_mat
from jaxgrasp.objects import ObjectGeometry
from jaxgrasp.shapes import MARGIN_CAP, _check_pose
from jaxgrasp.units import INCHES_PER_METRE

__all__ = ["Mesh", "MeshLayout", "MeshQuery", "load_mesh", "read_obj_groups",
           "PLANE_ANGLE_DEG", "MAX_RADIUS", "EXTENSIONS"]

#: Facets whose normals differ by less than this count as one contact plane (degrees).
PLANE_ANGLE_DEG = 30.0
#: The largest virtual-sphere radius :func:`load_mesh`'s tables serve by default (in); the CLI
#: raises it to the run's sphere radius where that is larger.
MAX_RADIUS = 0.5
#: Mesh file types :func:`load_mesh` reads.
EXTENSIONS = (".obj", ".stl", ".ply")
_FAR = 1.0e6                     # the padding triangle lies this far away (in)
_SEG_SAMPLES = 9                 # segment distance: two rounds of this many samples


class MeshQuery(NamedTuple):
    """:meth:`Mesh.sphere_query` of ``F`` virtual spheres (the load pose's frame, in).

    Attributes:
        p: ``[F, 3]`` sphere centres.
        u: ``[F, 3]`` distal directions.
        radius: ``[F]`` sphere radii.
        d2: ``[F, K]`` squared distance from each centre to each listed triangle.
        plane: ``[F, K]`` signed distance of each centre to each listed triangle's plane.
        tris: ``[F, K, 15]`` the listed triangles (:func:`triangle_frames`).
        sdf: ``[F]`` signed distance of each centre.
    """

    p: jax.Array
    u: jax.Array
    radius: jax.Array
    d2: jax.Array
    plane: jax.Array
    tris: jax.Array
    sdf: jax.Array


# ----------------------------------------------------------------------------- triangles


def triangle_frames(tri: np.ndarray) -> np.ndarray:
    """``[T, 15]`` per-triangle data of ``tri [T, 3, 3]``: origin (first vertex), in-plane
    unit axes ``e1`` (along the first edge) and ``e2``, unit normal ``n = e1 x e2``, and the
    2-D vertices ``(0, 0), (x1, 0), (x2, y2)`` as ``(x1, x2, y2)`` with ``y2 > 0``."""
    tri = np.asarray(tri, np.float64)
    o = tri[:, 0]
    a, b = tri[:, 1] - o, tri[:, 2] - o
    x1 = np.linalg.norm(a, axis=1)
    e1 = a / x1[:, None]
    n = np.cross(a, b)
    n /= np.linalg.norm(n, axis=1)[:, None]
    e2 = np.cross(n, e1)
    return np.concatenate([o, e1, e2, n, x1[:, None], np.sum(b * e1, 1)[:, None],
                           np.sum(b * e2, 1)[:, None]], axis=1)


def _local(p, t):
    """Plane distance and in-plane coordinates of points ``p [..., 3]`` against triangle
    data ``t [..., 15]`` (broadcasting)."""
    d = p - t[..., 0:3]
    return (jnp.sum(d * t[..., 9:12], -1), jnp.sum(d * t[..., 3:6], -1),
            jnp.sum(d * t[..., 6:9], -1))


def _edges(px, py, t):
    """The triangle's 2-D vertices relative to the point ``(px, py)``."""
    x1, x2, y2 = t[..., 12], t[..., 13], t[..., 14]
    return ((-px, -py), (x1 - px, -py), (x2 - px, y2 - py))


def _inplane(px, py, t):
    """Squared in-plane distance from ``(px, py)`` to the triangle and the offset ``(qx, qy)``
    from the point to its closest triangle point."""
    verts = _edges(px, py, t)
    best = qx = qy = None
    inside = True
    for i in range(3):
        (ax, ay), (bx, by) = verts[i], verts[(i + 1) % 3]
        ex, ey = bx - ax, by - ay
        inside = inside & (ax * ey - ay * ex >= 0.0)          # origin left of the edge
        ee = ex * ex + ey * ey
        s = jnp.clip(-(ax * ex + ay * ey) / jnp.maximum(ee, 1e-30), 0.0, 1.0)
        cx, cy = ax + s * ex, ay + s * ey
        c2 = cx * cx + cy * cy
        if best is None:
            best, qx, qy = c2, cx, cy
        else:
            closer = c2 < best
            best = jnp.where(closer, c2, best)
            qx, qy = jnp.where(closer, cx, qx), jnp.where(closer, cy, qy)
    zero = jnp.zeros_like(best)
    return (jnp.where(inside, zero, best), jnp.where(inside, zero, qx),
            jnp.where(inside, zero, qy))


def _angle(cross, dot):
    """``atan2(cross, dot)``, 0 for two zero arguments (a zero-length vector: ``atan2(0, -0)``
    would be ``pi``)."""
    zero = (cross == 0.0) & (dot == 0.0)
    return jnp.where(zero, 0.0, atan2(cross, jnp.where(zero, 1.0, dot)))


def _angle_sum(u, v):
    """``_angle(*u) + _angle(*v)`` for two angles of one sign whose sum lies in ``(-pi, pi)``
    (the two arcs of an edge seen from the disc's centre: parts of the edge's own angle), as
    ONE ``atan2`` of the product of the complex numbers ``dot + i cross``; a zero pair counts
    as angle 0, as in :func:`_angle`."""
    (c1, d1), (c2, d2) = u, v
    zero1, zero2 = (c1 == 0.0) & (d1 == 0.0), (c2 == 0.0) & (d2 == 0.0)
    d1, d2 = jnp.where(zero1, 1.0, d1), jnp.where(zero2, 1.0, d2)
    return _angle(c1 * d2 + d1 * c2, d1 * d2 - c1 * c2)


def disc_triangle_area(r2, px, py, t):
    """Exact area of the disc of squared radius ``r2`` centred at ``(px, py)`` ∩ the 2-D
    triangle of ``t``: the sum over the edges ``(a, b)`` (relative to the centre) of the
    signed area of disc ∩ triangle ``(0, a, b)``: circular sectors where the edge is outside
    the disc, the triangle on the chord inside it."""
    r2 = jnp.maximum(r2, 0.0)
    verts = _edges(px, py, t)
    total = 0.0
    for i in range(3):
        (ax, ay), (bx, by) = verts[i], verts[(i + 1) % 3]
        dx, dy = bx - ax, by - ay
        qa = dx * dx + dy * dy
        qb = ax * dx + ay * dy
        qc = ax * ax + ay * ay - r2
        disc = qb * qb - qa * qc
        root = jnp.sqrt(jnp.maximum(disc, 0.0))
        inv = 1.0 / jnp.maximum(qa, 1e-30)
        t0 = jnp.clip((-qb - root) * inv, 0.0, 1.0)
        t1 = jnp.clip((-qb + root) * inv, 0.0, 1.0)
        t0 = jnp.where(disc > 0.0, t0, 1.0)
        t1 = jnp.where(disc > 0.0, t1, 1.0)
        p0x, p0y = ax + t0 * dx, ay + t0 * dy
        p1x, p1y = ax + t1 * dx, ay + t1 * dy
        sector = _angle_sum((ax * p0y - ay * p0x, ax * p0x + ay * p0y),
                            (p1x * by - p1y * bx, p1x * bx + p1y * by))
        total = total + 0.5 * r2 * sector + 0.5 * (p0x * p1y - p0y * p1x)
    return jnp.abs(total)


def _solid_angle(p, t):
    """Signed solid angle of each triangle seen from ``p`` (Van Oosterom & Strackee)."""
    o, e1, e2 = t[..., 0:3], t[..., 3:6], t[..., 6:9]
    a = o - p
    b = a + t[..., 12:13] * e1
    c = a + t[..., 13:14] * e1 + t[..., 14:15] * e2
    la, lb, lc = (jnp.linalg.norm(v, axis=-1) for v in (a, b, c))
    det = jnp.sum(a * jnp.cross(b, c), -1)
    den = (la * lb * lc + jnp.sum(a * b, -1) * lc + jnp.sum(a * c, -1) * lb
           + jnp.sum(b * c, -1) * la)
    return 2.0 * jnp.arctan2(det, den)


@jax.jit
def winding_number(points, tris):
    """``[P]`` generalised winding number of points ``[P, 3]`` against triangles ``[T, 15]``
    (the sum of their signed solid angles over 4 pi; chunks of 256 points)."""
    n = points.shape[0]
    chunk = 256
    pad = (-n) % chunk
    pts = jnp.concatenate([points, jnp.zeros((pad, 3), points.dtype)]).reshape(-1, chunk, 3)
    one = lambda block: jnp.sum(_solid_angle(block[:, None, :], tris[None]), axis=1)
    return jax.lax.map(one, pts).reshape(-1)[:n] / (4.0 * math.pi)


# ----------------------------------------------------------------------------- reading


def read_obj_groups(path: str) -> list[np.ndarray]:
    """The triangles ``[T_g, 3, 3]`` of each ``o``/``g`` group of an OBJ file (file units;
    polygons fan-triangulated, negative indices resolved); groups without faces dropped."""
    verts, groups, current = [], [], []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v" and len(parts) >= 4:
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] in ("o", "g"):
                if current:
                    groups.append(current)
                current = []
            elif parts[0] == "f" and len(parts) >= 4:
                idx = [int(x.split("/")[0]) for x in parts[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                current += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
    if current:
        groups.append(current)
    v = np.asarray(verts, np.float64).reshape(-1, 3)
    return [v[np.asarray(g)] for g in groups]


def _read(path: str):
    """``(vertices [V, 3], faces [T, 3], pieces [list of [V_k, 3]] or None)`` in file units."""
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ValueError(f"could not read mesh file {path}: {e}") from e
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), np.int64).reshape(-1, 3)
    pieces = None
    if path.lower().endswith(".obj"):
        groups = read_obj_groups(path)
        if len(groups) > 1:
            pieces = [np.unique(g.reshape(-1, 3), axis=0) for g in groups]
    return vertices, faces, pieces


def _convex_pieces(vertices, faces, label):
    """Collision pieces of a single mesh: itself when convex, else CoACD's parts or (without
    the ``coacd`` package) the convex hull."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=True)
    if mesh.is_convex:
        return [np.asarray(mesh.vertices)]
    try:
        import coacd
    except ImportError:
        warnings.warn(f"{label}: not convex and coacd is not installed; physics uses its "
                      f"convex hull (pip install coacd to split it).", stacklevel=3)
        return [np.asarray(mesh.convex_hull.vertices)]
    parts = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces))
    return [np.asarray(v, np.float64) for v, _ in parts]


# ----------------------------------------------------------------------------- the object


class _MeshInfo:
    """Static description of a :class:`Mesh` (the pytree's aux data; equal by identity):
    ``label``, ``vertices``, ``faces``, ``pieces``, ``volume``, ``dims``, ``source``, the load
    pose in float64 (``pose_position``, ``pose_rotation``: for :meth:`Mesh.geometry` only) and
    ``max_radius``.  Of these only ``max_radius`` (a load setting) enters traced code."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


class MeshLayout(NamedTuple):
    """Where a :class:`Mesh`'s tables lie (pytree leaves, float32 unless said; in).

    They are arrays, not constants of the trace, so that two meshes whose tables have the
    same (bucketed) shapes lower to the same program.

    Attributes:
        cell_origin: ``[3]`` the low corner of cell ``(0, 0, 0)``.
        cell_size: ``[]`` the edge of a cell.
        cell_dims: ``[3]`` int32 cells per axis (the real ones; rows of ``cells`` beyond
            their product are padding and never read).
        grid_origin: ``[3]`` grid point ``(0, 0, 0)`` of the signed-distance grid.
        grid_step: ``[]`` the grid's spacing.
        grid_cells: ``[3]`` int32 grid cells per axis (grid points - 1; entries of ``sdf``
            beyond them are padding and never read).
        pose_position: ``[3]`` where the file's origin was put at load (hand frame).
        pose_rotation: ``[3, 3]`` the hand-from-file rotation at load.
    """

    cell_origin: jax.Array
    cell_size: jax.Array
    cell_dims: jax.Array
    grid_origin: jax.Array
    grid_step: jax.Array
    grid_cells: jax.Array
    pose_position: jax.Array
    pose_rotation: jax.Array


@jax.tree_util.register_pytree_node_class
class Mesh:
    """A triangle mesh in the hand frame (in), built by :func:`load_mesh`.

    Fields (pytree leaves), their shapes padded to buckets (:func:`load_mesh`):
    ``tris [T', 15]`` triangle data (:func:`triangle_frames`; ``T' >= T + 1``, rows from
    ``T`` on the far-away padding triangle), ``sharp [T', 3]`` whether each triangle edge is a
    sharp edge, ``cells [C', K]`` the triangles listed per cell (``C' >= C``, padding entries
    and rows the padding triangle), ``sdf [Gx', Gy', Gz', 8]`` the signed-distance grid (each
    grid cell's 8 corner values, x-major; at least ``layout.grid_cells``), ``layout``
    (:class:`MeshLayout`: origins, spacings, real dims, load pose), ``position [3]`` the
    volume centroid, ``scale []`` the largest centroid-vertex distance, ``moved`` the pose
    change since load.  ``info`` (static) holds the description (the drawing, the pieces,
    the volume) and ``max_radius``, which stays a constant of the trace: it is a load setting,
    the same for every mesh of a run, not a per-mesh number.
    """

    kind = "mesh"

    def __init__(self, tris, sharp, cells, sdf, layout, position, scale, info, moved=None):
        self.tris, self.sharp, self.cells, self.sdf = tris, sharp, cells, sdf
        self.layout, self.position, self.scale, self.info = layout, position, scale, info
        # (rotation [3, 3], translation [3]) from the load pose to the current one
        self.moved = (jnp.eye(3, dtype=jnp.float32), jnp.zeros(3, jnp.float32)) \
            if moved is None else moved

    def tree_flatten(self):
        return (self.tris, self.sharp, self.cells, self.sdf, self.layout, self.position,
                self.scale, self.moved), self.info

    def posed(self, position, rotation) -> Mesh:
        """This mesh with its file origin at ``position [3]`` (in) and hand-from-file
        ``rotation [3, 3]`` (traces: the tables stay in the load pose and queries are moved
        into it)."""
        lay = self.layout
        rot = jnp.asarray(rotation, jnp.float32) @ lay.pose_rotation.T
        t = jnp.asarray(position, jnp.float32) - rot @ lay.pose_position
        return Mesh(self.tris, self.sharp, self.cells, self.sdf, lay, self.position,
                    self.scale, self.info, (rot, t))

    def pose(self):
        """``(origin [3], rotation [3, 3])``: where the file's origin is (in) and the
        hand-from-file rotation, now (traceable)."""
        rot, t = self.moved
        return rot @ self.layout.pose_position + t, rot @ self.layout.pose_rotation

    def _in(self, p):
        """Hand-frame points ``[..., 3]`` in the load pose's frame."""
        rot, t = self.moved
        return vec_mat(p - t, rot)

    def _out(self, p, translate=True):
        rot, t = self.moved
        return vec_mat(p, rot.T) + (t if translate else 0.0)

    @classmethod
    def tree_unflatten(cls, info, children):
        *rest, moved = children
        return cls(*rest, info, moved)

    def __repr__(self) -> str:
        return f"Mesh({self.info.label}, {len(self.info.faces)} triangles, K={self.k})"

    @property
    def k(self) -> int:
        """Triangles listed per cell (the table's width, padding included)."""
        return int(self.cells.shape[-1])

    # -- description
    @property
    def center(self) -> jax.Array:
        """``[3]`` the volume centroid (the torque reference of the metrics), in."""
        return self._out(self.position)

    def torque_scale(self) -> jax.Array:
        """``[]`` the largest centroid-vertex distance, in (float32)."""
        return jnp.asarray(self.scale, jnp.float32)

    def geometry(self) -> ObjectGeometry:
        """:class:`~jaxgrasp.objects.ObjectGeometry`: triangles, pieces, volume, source."""
        i = self.info
        rot, t = (np.asarray(v, np.float64) for v in self.moved)
        move = lambda v: np.asarray(v) @ rot.T + t
        return ObjectGeometry("mesh", rot @ i.pose_position + t, rot @ i.pose_rotation,
                              dict(i.dims), move(i.vertices), i.faces.tolist(), i.label,
                              tuple(move(p) for p in i.pieces), i.volume, dict(i.source))

    # -- the tables
    def _gather(self, p):
        """``[..., K, 15]`` data of the triangles listed in the cell of each point."""
        lay = self.layout
        idx = jnp.floor((p - lay.cell_origin) / lay.cell_size).astype(jnp.int32)
        dims = lay.cell_dims
        idx = jnp.clip(idx, 0, dims - 1)            # the real dims: padding rows never read
        flat = (idx[..., 0] * dims[1] + idx[..., 1]) * dims[2] + idx[..., 2]
        tri_idx = self.cells[flat]
        sharp = None if self.sharp is None else self.sharp[tri_idx]
        return self.tris[tri_idx], sharp

    def grid_sdf(self, p):
        """Trilinear signed-distance grid value ``[...]`` at points ``[..., 3]`` of the load
        pose's frame (outside the grid: the value at the nearest grid point plus the
        distance to it), in.  ``sdf`` stores each grid cell's eight corner values together:
        one gather per point; the clipping uses the real grid (``layout.grid_cells``), so the
        padding beyond it is never read."""
        lay = self.layout
        cells = lay.grid_cells
        g = (p - lay.grid_origin) / lay.grid_step
        gc = jnp.clip(g, 0.0, cells.astype(p.dtype))
        outside = jnp.linalg.norm((g - gc) * lay.grid_step, axis=-1)
        i0 = jnp.clip(jnp.floor(gc).astype(jnp.int32), 0, cells - 1)
        f = gc - i0
        corner = self.sdf[i0[..., 0], i0[..., 1], i0[..., 2]]          # [..., 8]
        fx, fy, fz = f[..., 0:1], f[..., 1:2], f[..., 2:3]
        c = corner[..., 0::2] * (1 - fz) + corner[..., 1::2] * fz       # (x, y) pairs
        c = c[..., 0::2] * (1 - fy) + c[..., 1::2] * fy
        c = c[..., 0] * (1 - fx[..., 0]) + c[..., 1] * fx[..., 0]
        return c + outside

    def _near(self, p):
        """Per point: listed triangles, squared distances ``[..., K]``, plane distances, and
        the nearest one's index, squared distance and closest point; plus the signed
        distance."""
        t, sharp = self._gather(p)
        pe = p[..., None, :]
        d, px, py = _local(pe, t)
        ip2, qx, qy = _inplane(px, py, t)
        d2 = d * d + ip2
        k = jnp.argmin(d2, axis=-1)
        take = lambda a: jnp.take_along_axis(a, k[..., None], axis=-1)[..., 0]
        best2 = take(d2)
        tk = jnp.take_along_axis(t, k[..., None, None], axis=-2)[..., 0, :]
        closest = (p + take(qx)[..., None] * tk[..., 3:6] + take(qy)[..., None] * tk[..., 6:9]
                   - take(d)[..., None] * tk[..., 9:12])
        near = best2 < self.info.max_radius ** 2
        grid = self.grid_sdf(p)
        sign = jnp.where(grid < 0.0, -1.0, 1.0)
        sdf = jnp.where(near, sign * jnp.sqrt(best2), grid)
        return t, sharp, d2, d, k, tk, closest, near, sdf

    # -- point queries
    def signed_distance(self, points):
        """Signed distance ``[...]`` (in): exact magnitude within ``max_radius`` of the
        surface (sign from the grid), beyond it the grid's value, which saturates at
        ``+-max_radius`` (plus the distance to the grid outside it)."""
        return _compiled(self, "_sdf_impl", points)

    def _sdf_impl(self, points):
        return self._near(self._in(points))[-1]

    def closest_point(self, points):
        """Closest surface point ``[..., 3]`` (exact within ``max_radius``; beyond, one step
        down the grid's gradient)."""
        return _compiled(self, "_closest_impl", points)

    def _closest_impl(self, points):
        points = self._in(points)
        _, _, _, _, _, _, closest, near, sdf = self._near(points)
        step = points - sdf[..., None] * self._grad(points)
        return self._out(jnp.where(near[..., None], closest, step))

    def _grad(self, p, h=None):
        h = self.layout.grid_step * 0.5 if h is None else h
        e = jnp.eye(3, dtype=p.dtype) * h
        g = jnp.stack([self.grid_sdf(p + e[i]) - self.grid_sdf(p - e[i]) for i in range(3)], -1)
        n2 = jnp.sum(g * g, -1, keepdims=True)
        return jnp.where(n2 > 0, g / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0)), 0.0)

    def surface_normal(self, points):
        """Unit outward normal ``[..., 3]``: ``(x - closest) / distance`` outside, the nearest
        triangle's normal inside or on it (within ``max_radius``); the grid gradient beyond."""
        return _compiled(self, "_normal_impl", points)

    def _normal_impl(self, points):
        points = self._in(points)
        _, _, _, _, _, tk, closest, near, sdf = self._near(points)
        diff = points - closest
        dist2 = jnp.sum(diff * diff, -1, keepdims=True)
        n_tri = tk[..., 9:12]
        n_tri = jnp.where(jnp.sum(n_tri * diff, -1, keepdims=True) * sdf[..., None] < 0,
                          -n_tri, n_tri)
        out = (sdf[..., None] > 0) & (dist2 > 1e-12)
        n = jnp.where(out, diff / jnp.sqrt(jnp.where(dist2 > 0, dist2, 1.0)), n_tri)
        return self._out(jnp.where(near[..., None], n, self._grad(points)), translate=False)

    def sphere_area(self, centers, radius):
        """Exact surface area (in^2) inside spheres at ``centers [..., 3]`` of ``radius``
        (in, at most ``max_radius``; larger radii give NaN)."""
        return _compiled(self, "_area_impl", centers, radius)

    def _area_impl(self, centers, radius):
        centers = self._in(centers)
        t, _ = self._gather(centers)
        r = jnp.broadcast_to(jnp.asarray(radius, centers.dtype), centers.shape[:-1])
        return self._area_from(t, centers, r)

    def _area_from(self, t, p, r):
        d, px, py = _local(p[..., None, :], t)
        rho2 = (r[..., None] - jnp.abs(d)) * (r[..., None] + jnp.abs(d))
        area = jnp.sum(jnp.where(rho2 > 0, disc_triangle_area(rho2, px, py, t), 0.0), -1)
        return jnp.where(r <= self.info.max_radius * (1 + 1e-6), area, jnp.nan)

    def contact_planes(self, centers, radius, depth=0.0):
        """Contact planes ``[...]`` (float, at most 3) that spheres reach ``depth`` into
        (module docstring)."""
        return _compiled(self, "_planes_impl", centers, radius, depth)

    def _planes_impl(self, centers, radius, depth):
        centers = self._in(centers)
        t, _ = self._gather(centers)
        d, px, py = _local(centers[..., None, :], t)
        ip2, _, _ = _inplane(px, py, t)
        reach = jnp.maximum(jnp.asarray(radius, centers.dtype) - depth, 0.0)
        return _plane_groups(d * d + ip2, t[..., 9:12], jnp.square(reach)[..., None])

    def fingertip_contacts(self, tips, radius, touch_tolerance=0.0):
        """``(points [F, 3], inward normals [F, 3], active [F])``: closest surface points,
        normals into the object (outside: towards the closest point; inside: minus the
        nearest triangle's outward normal), signed distance below ``radius +
        touch_tolerance``."""
        return _compiled(self, "_contacts_impl", tips, radius, touch_tolerance)

    def _contacts_impl(self, tips, radius, touch_tolerance):
        p = jnp.asarray(tips, jnp.float32)
        points = self._closest_impl(p)
        normals = -self._normal_impl(p)
        sdf = self._sdf_impl(p)
        rad = jnp.broadcast_to(jnp.asarray(radius, jnp.float32), sdf.shape)
        return points, normals, sdf < rad + touch_tolerance

    def contact_margin(self, tips):
        """``[F]`` distance (in) from each fingertip's contact point to the nearest sharp
        edge among the listed triangles, at most :data:`~jaxgrasp.shapes.MARGIN_CAP`."""
        return _compiled(self, "_margin_impl", tips)

    def _margin_impl(self, tips):
        p = self._in(jnp.asarray(tips, jnp.float32))
        t, sharp, _, _, _, _, closest, _, _ = self._near(p)
        o, e1, e2 = t[..., 0:3], t[..., 3:6], t[..., 6:9]
        v = (o, o + t[..., 12:13] * e1, o + t[..., 13:14] * e1 + t[..., 14:15] * e2)
        c = closest[..., None, :]
        best = jnp.full(p.shape[:-1], MARGIN_CAP, p.dtype)
        for i in range(3):
            a, b = v[i], v[(i + 1) % 3]
            ab = b - a
            s = jnp.clip(jnp.sum((c - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-30),
                         0.0, 1.0)
            dist = jnp.linalg.norm(c - a - s[..., None] * ab, axis=-1)
            best = jnp.minimum(best, jnp.min(jnp.where(sharp[..., i] > 0, dist, MARGIN_CAP),
                                             -1))
        return best

    # -- the fitness's shared query
    def sphere_query(self, centres, directions, radius) -> MeshQuery:
        """:class:`MeshQuery` of spheres at ``centres`` (3-tuple of ``[F]``) with distal
        ``directions`` and ``radius`` (``[]`` or ``[F]``, at most ``max_radius``)."""
        p = self._in(jnp.stack(jnp.broadcast_arrays(*centres), -1))
        u = vec_mat(jnp.stack(jnp.broadcast_arrays(*directions), -1), self.moved[0])
        r = jnp.broadcast_to(jnp.asarray(radius, p.dtype), p.shape[:-1])
        t, _, d2, d, _, _, _, _, sdf = self._near(p)
        return MeshQuery(p, u, r, d2, d, t, sdf)

    def query_signed_distance(self, query):
        """``[F]`` signed distance of each centre, in."""
        return query.sdf

    def query_surface_distance2(self, query):
        """``[F]`` squared distance to the surface (exact within ``max_radius``), in^2."""
        q = query
        return jnp.minimum(jnp.min(q.d2, -1), jnp.square(q.sdf))

    def query_planes_within(self, query, reach2):
        """``[F]`` contact planes (greedy normal groups) of the triangles within reach."""
        q = query
        return _plane_groups(q.d2, q.tris[..., 9:12], jnp.asarray(reach2)[..., None])

    def query_sphere_area(self, query, radius, assume_thick=False):
        """``[]`` total exact surface area inside the spheres, in^2."""
        del radius, assume_thick
        return jnp.sum(self._area_from(query.tris, query.p, query.radius))

    def query_normal_split(self, query):
        """``((u . n)^2, |u - (u . n) n|^2)`` against the nearest listed triangle's normal."""
        q = query
        k = jnp.argmin(q.d2, -1)
        n = jnp.take_along_axis(q.tris[..., 9:12], k[..., None, None], axis=-2)[..., 0, :]
        un = jnp.sum(q.u * n, -1)
        return un * un, jnp.maximum(jnp.sum(q.u * q.u, -1) - un * un, 0.0)

    def segment_signed_distance_c(self, a, b, end_trim=None):
        """Smallest grid signed distance (in) along segments ``a -> b`` (component form):
        :data:`_SEG_SAMPLES` uniform samples, then as many again within one spacing of the
        best (parameter resolution 1/32 of the segment; the grid's own error applies)."""
        a = jnp.stack(jnp.broadcast_arrays(*a), -1)
        b = jnp.stack(jnp.broadcast_arrays(*b), -1)
        if end_trim is not None:
            length = jnp.linalg.norm(b - a, axis=-1, keepdims=True)
            keep = jnp.maximum(1.0 - jnp.asarray(end_trim)[..., None]
                               / jnp.maximum(length, 1e-9), 0.0)
            b = a + keep * (b - a)
        a, b = self._in(a), self._in(b)
        d = b - a
        at = lambda t: self.grid_sdf(a[..., None, :] + t[..., None] * d[..., None, :])
        ts = jnp.linspace(0.0, 1.0, _SEG_SAMPLES, dtype=a.dtype)
        coarse = at(jnp.broadcast_to(ts, a.shape[:-1] + ts.shape))
        h = 1.0 / (_SEG_SAMPLES - 1)
        best = jnp.argmin(coarse, -1).astype(a.dtype) * h
        fine = at(jnp.clip(best[..., None] + jnp.linspace(-h, h, _SEG_SAMPLES, dtype=a.dtype),
                           0.0, 1.0))
        return jnp.minimum(jnp.min(coarse, -1), jnp.min(fine, -1))

    def segment_gap2_c(self, a, b, end_trim=None):
        """Squared outside distance (in^2) of segments (:meth:`segment_signed_distance_c`)."""
        return jnp.square(jnp.maximum(self.segment_signed_distance_c(a, b, end_trim), 0.0))


def _plane_groups(d2, normals, reach2):
    """Greedy normal groups (at most 3) of the triangles with ``d2 < reach2``, nearest first:
    ``d2 [..., K]``, ``normals [..., K, 3]`` -> ``[...]`` float count."""
    cos = math.cos(math.radians(PLANE_ANGLE_DEG))
    touched = d2 < reach2
    free = touched
    count = jnp.zeros(d2.shape[:-1], d2.dtype)
    for _ in range(3):
        k = jnp.argmin(jnp.where(free, d2, jnp.inf), -1)
        found = jnp.any(free, -1)
        rep = jnp.take_along_axis(normals, k[..., None, None], axis=-2)
        same = jnp.sum(normals * rep, -1) >= cos
        free = free & ~same
        count = count + found.astype(d2.dtype)
    return count


@functools.partial(jax.jit, static_argnums=1)
def _compiled(obj, method: str, *args):
    return getattr(obj, method)(*args)


# ----------------------------------------------------------------------------- loading


def _sharp_edges(vertices, faces, angle_deg):
    """``[T, 3]`` whether edge ``(v_i, v_{i+1})`` of each face is sharp: an open boundary, a
    non-manifold edge, or a dihedral angle above ``angle_deg``."""
    n = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                 vertices[faces[:, 2]] - vertices[faces[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1), 1e-300)[:, None]
    # weld coincident vertices so that pieces and split seams share edges
    _, weld = np.unique(np.round(vertices, 9), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    edges = {}
    for f, tri in enumerate(faces):
        for i in range(3):
            key = tuple(sorted((weld[tri[i]], weld[tri[(i + 1) % 3]])))
            edges.setdefault(key, []).append((f, i))
    sharp = np.zeros((len(faces), 3), bool)
    cos = math.cos(math.radians(angle_deg))
    for uses in edges.values():
        if len(uses) != 2:
            for f, i in uses:
                sharp[f, i] = True
            continue
        (f0, i0), (f1, i1) = uses
        if np.dot(n[f0], n[f1]) < cos:
            sharp[f0, i0] = sharp[f1, i1] = True
    return sharp


def load_mesh(path, scale=1.0, position=(0.0, 0.0, 0.0), rotation=None, unit="m", *,
              max_radius=MAX_RADIUS, cell_size=0.15, grid_step=0.125, max_listed=512,
              bucket=True) -> Mesh:
    """Load a mesh file as a :class:`Mesh` (hand frame, inches).

    Args:
        path: an OBJ, STL or PLY file.
        scale: factor applied to the file's coordinates (before the unit conversion).
        position: ``[3]`` where the file's origin goes in the hand frame, in.
        rotation: ``[3, 3]`` hand-from-file rotation (default identity).
        unit: the file's length unit, ``"m"`` (default, converted to inches) or ``"in"``.
        max_radius: the largest sphere radius the cell table serves exactly, in (areas of
            larger spheres are NaN; :class:`~jaxgrasp.problem.GraspProblem` refuses them).
        cell_size: edge of a table cell, in.
        grid_step: spacing of the signed-distance grid, in.
        max_listed: most triangles a cell lists; a cell with more keeps the nearest ones and
            a warning says so.
        bucket: pad the tables to bucket shapes (module docstring), so that meshes of
            similar size share compiled programs; ``False`` keeps the mesh's own shapes
            (the same results; for tests).

    Raises:
        ValueError: a missing file, an unsupported extension, an empty mesh, vertices with
            NaN or inf, a zero, negative or non-finite ``scale`` or ``max_radius``, an unknown
            ``unit``.
    """
    path = os.path.abspath(os.fspath(path))
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise ValueError(f"mesh file {path} does not exist.")
    ext = os.path.splitext(path)[1].lower()
    if ext not in EXTENSIONS:
        raise ValueError(f"mesh file {name} has unsupported extension {ext!r}; use one of "
                         f"{', '.join(EXTENSIONS)}.")
    if not (np.isscalar(scale) and np.isfinite(scale) and scale > 0):
        raise ValueError(f"mesh scale must be a finite number > 0, got {scale!r}.")
    if unit not in ("m", "in"):
        raise ValueError(f"mesh unit must be 'm' or 'in', got {unit!r}.")
    if not (np.isscalar(max_radius) and np.isfinite(max_radius) and max_radius > 0):
        raise ValueError(f"mesh max_radius must be a finite number > 0 (in), got "
                         f"{max_radius!r}.")
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    position = np.asarray(position, np.float64)
    _check_pose("Mesh", position, rotation)
    vertices, faces, pieces = _read(path)
    if len(faces) == 0 or len(vertices) == 0:
        raise ValueError(f"mesh file {name} holds no triangles.")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"mesh file {name} has vertices with NaN or inf coordinates.")
    factor = float(scale) * (INCHES_PER_METRE if unit == "m" else 1.0)
    place = lambda v: (np.asarray(v, np.float64) * factor) @ rotation.T + position
    vertices = place(vertices)
    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keep = area2 > 1e-12 * max(np.max(area2), 1e-300)
    faces, tri = faces[keep], tri[keep]
    label = f"mesh {name} x{scale:g}"
    if pieces is None:
        pieces = _convex_pieces(vertices, faces, label)
    else:
        pieces = [place(p) for p in pieces]
    return _build(vertices, faces, tri, pieces, label, path, float(scale), unit, position,
                  rotation, max_radius, cell_size, grid_step, max_listed, bucket)


def _build(vertices, faces, tri, pieces, label, path, scale, unit, position, rotation,
           max_radius, cell_size, grid_step, max_listed, bucket) -> Mesh:
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if mesh.is_watertight:
        volume, centroid = abs(float(mesh.volume)), np.asarray(mesh.center_mass)
    else:
        hulls = [trimesh.convex.convex_hull(p) for p in pieces]
        vols = np.array([h.volume for h in hulls])
        volume = float(vols.sum())
        centroid = np.sum([h.center_mass * v for h, v in zip(hulls, vols, strict=True)],
                          axis=0) / max(volume, 1e-300)
    frames = triangle_frames(tri)
    pad = np.zeros((1, 15))
    pad[0, 0:3] = _FAR
    pad[0, 3], pad[0, 7], pad[0, 11] = 1.0, 1.0, 1.0
    tris = np.concatenate([frames, pad]).astype(np.float32)
    sharp = np.concatenate([_sharp_edges(vertices, faces, PLANE_ANGLE_DEG),
                            np.zeros((1, 3), bool)]).astype(np.float32)
    lo, hi = vertices.min(0), vertices.max(0)
    tri_j = jnp.asarray(frames, jnp.float32)

    # cell table
    c_origin = lo - max_radius
    c_dims = np.maximum(np.ceil((hi + max_radius - c_origin) / cell_size).astype(int), 1)
    reach = max_radius + 0.5 * math.sqrt(3.0) * cell_size
    cells = _list_triangles(c_origin, c_dims, cell_size, tris, reach, max_listed, label)

    # signed-distance grid over the table's region: distances from the cell lists (exact
    # within max_radius of the surface, larger beyond), signs from the winding number
    margin = max_radius + grid_step
    g_origin = lo - margin
    g_dims = np.ceil((hi + margin - g_origin) / grid_step).astype(int) + 1
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    layout = MeshLayout(f32(c_origin), f32(cell_size), jnp.asarray(c_dims, jnp.int32),
                        f32(g_origin), f32(grid_step), jnp.asarray(g_dims - 1, jnp.int32),
                        f32(position), f32(rotation))
    ax = [g_origin[i] + np.arange(g_dims[i]) * grid_step for i in range(3)]
    pts = jnp.asarray(np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3), jnp.float32)
    dist = np.minimum(np.asarray(_table_distance(jnp.asarray(tris), jnp.asarray(cells), pts,
                                                 layout)), max_radius)
    in_box = np.all((np.asarray(pts) >= lo - 1e-6) & (np.asarray(pts) <= hi + 1e-6), axis=1)
    wind = np.zeros(len(in_box))
    wind[in_box] = np.asarray(winding_number(pts[in_box], tri_j))
    sdf = np.where(np.abs(wind) >= 0.5, -dist, dist).reshape(tuple(g_dims)).astype(np.float32)
    sdf = np.stack([sdf[dx:sdf.shape[0] - 1 + dx, dy:sdf.shape[1] - 1 + dy,
                        dz:sdf.shape[2] - 1 + dz]
                    for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], axis=-1)
    if bucket:
        tris, sharp, cells, sdf = _pad_to_buckets(tris, sharp, cells, sdf)

    info = _MeshInfo(max_radius=float(max_radius), label=label,
        vertices=vertices, faces=np.asarray(faces), pieces=[np.asarray(p) for p in pieces],
        volume=volume, pose_position=position, pose_rotation=rotation,
        dims={"scale": scale, "unit": unit, "extents": (hi - lo)},
        source={"file": path, "scale": scale, "unit": unit})
    scale_r = float(np.max(np.linalg.norm(vertices - centroid, axis=1)))
    return Mesh(jnp.asarray(tris), jnp.asarray(sharp), jnp.asarray(cells), jnp.asarray(sdf),
                layout, f32(centroid), f32(scale_r), info)


def _bucket(n: int) -> int:
    """The bucket of a table length ``n``: the next power of two (at least 1)."""
    return 1 << max(int(n) - 1, 0).bit_length()


def _bucket_k(k: int) -> int:
    """The bucket of the list width ``K``: the next multiple of 8 (a query's cost grows with
    ``K``, so it is padded little; the other lengths only size the tables)."""
    return -(-int(k) // 8) * 8


def _pad_to_buckets(tris, sharp, cells, sdf):
    """The tables padded to their buckets: ``tris``/``sharp`` rows to :func:`_bucket` of
    ``T + 1`` (copies of the padding triangle, not sharp), ``cells`` to :func:`_bucket` of
    ``C`` rows and :func:`_bucket_k` of ``K`` columns (entries: the padding triangle), each
    ``sdf`` grid axis to :func:`_bucket` (edge values).  No lookup reads the padding: cell
    and grid indices are clipped to the real dims (:class:`MeshLayout`), a padding triangle is
    never within reach nor nearer than a real one, and it adds no area."""
    pad_index = len(tris) - 1
    n = _bucket(len(tris))
    tris = np.pad(tris, [(0, n - len(tris)), (0, 0)], mode="edge")
    sharp = np.pad(sharp, [(0, n - len(sharp)), (0, 0)])
    c, k = cells.shape
    cells = np.pad(cells, [(0, _bucket(c) - c), (0, _bucket_k(k) - k)],
                   constant_values=pad_index)
    sdf = np.pad(sdf, [(0, _bucket(g) - g) for g in sdf.shape[:3]] + [(0, 0)], mode="edge")
    return tris, sharp, cells, sdf


@jax.jit
def _table_distance(tris, cells, points, layout):
    """``[P]`` distance from points to the nearest triangle their cell lists."""
    probe = Mesh(tris, None, cells, None, layout, None, None, None)

    def one(block):
        t, _ = probe._gather(block)
        d, px, py = _local(block[..., None, :], t)
        ip2, _, _ = _inplane(px, py, t)
        return jnp.sqrt(jnp.min(d * d + ip2, -1))

    n = points.shape[0]
    pad = (-n) % 1024
    pts = jnp.concatenate([points, jnp.zeros((pad, 3), points.dtype)]).reshape(-1, 1024, 3)
    return jax.lax.map(one, pts).reshape(-1)[:n]


@jax.jit
def _pair_distance2(points, tris):
    """``[..., K]`` squared distances of ``points [..., 3]`` to ``tris [..., K, 15]``."""
    d, px, py = _local(points[..., None, :], tris)
    ip2, _, _ = _inplane(px, py, tris)
    return d * d + ip2


def _within(points, tris, cand, reach):
    """Per point the candidate triangles (indices ``cand [P, M]`` into ``tris``) within
    ``reach``: ``(hit [P, M], d2 [P, M])``."""
    d2 = np.concatenate([np.asarray(_pair_distance2(jnp.asarray(points[i:i + 2048], jnp.float32),
                                                    jnp.asarray(tris[cand[i:i + 2048]])))
                         for i in range(0, len(points), 2048)])
    return d2 <= reach * reach, d2


def _list_triangles(c_origin, c_dims, cell_size, tris, reach, max_listed, label):
    """``[C, K]`` indices of the triangles within ``reach`` of each cell centre, nearest
    first, padded with the padding triangle (the last of ``tris``).  Candidates come from
    blocks of 4^3 cells (every triangle within ``reach`` plus the block's half-diagonal of
    the block centre), then exact distances per cell."""
    pad_index = len(tris) - 1
    block = 4
    b_dims = -(-np.asarray(c_dims) // block)
    b_size = block * cell_size
    ax = [c_origin[i] + (np.arange(b_dims[i]) + 0.5) * b_size for i in range(3)]
    b_centres = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    every = np.broadcast_to(np.arange(pad_index), (len(b_centres), pad_index))
    b_hit, _ = _within(b_centres, tris, every, reach + 0.5 * math.sqrt(3.0) * b_size)
    m = int(max(b_hit.sum(1).max(initial=1), 1))
    b_cand = np.argsort(~b_hit, axis=1, kind="stable")[:, :m]
    b_cand = np.where(np.take_along_axis(b_hit, b_cand, 1), b_cand, pad_index)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in c_dims], indexing="ij"), -1)
    idx = idx.reshape(-1, 3)
    centres = c_origin + (idx + 0.5) * cell_size
    bi = idx // block
    cand = b_cand[(bi[:, 0] * b_dims[1] + bi[:, 1]) * b_dims[2] + bi[:, 2]]
    hit, d2 = _within(centres, tris, cand, reach)
    k = int(max(hit.sum(1).max(initial=1), 1))
    if k > max_listed:
        warnings.warn(f"{label}: a cell lists {k} triangles, more than max_listed="
                      f"{max_listed}; the farthest are dropped (areas may be short there).",
                      stacklevel=3)
        k = max_listed
    k = min(int(math.ceil(k / 4) * 4), cand.shape[1])
    order = np.argsort(np.where(hit, d2, np.inf), axis=1, kind="stable")[:, :k]
    ok = np.take_along_axis(hit, order, 1)
    return np.where(ok, np.take_along_axis(cand, order, 1), pad_index).astype(np.int32)
