"""A hand model's collision geoms as polygons, posed by MuJoCo (for pictures).

:func:`posed_geoms` puts a hand read from a model (``hand.info.model_path``) at a genome
``q`` with mj_kinematics (:func:`jaxgrasp.physics.posed_data`) and returns every collision
geom (contype or conaffinity set) as a surface of polygons in the hand frame (the root body's
frame), inches: boxes, spheres, capsules, cylinders, ellipsoids and meshes (the mesh's own
faces). Needs mujoco; :mod:`jaxgrasp.viz` imports it only for hands with a model.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from jaxgrasp import physics

__all__ = ["PosedGeom", "posed_geoms", "geom_surface"]

_N_U, _N_V = 16, 9  # segments around / along a round surface


class PosedGeom(NamedTuple):
    """One collision geom of a posed hand.

    Attributes:
        kind: ``"box"``, ``"sphere"``, ``"capsule"``, ``"cylinder"``, ``"ellipsoid"`` or
            ``"mesh"``.
        vertices: ``[V, 3]`` hand frame, in.
        faces: polygons as vertex-index lists, counter-clockwise seen from outside.
        finger: the finger whose chain carries it, ``-1`` for the palm.
    """

    kind: str
    vertices: np.ndarray
    faces: list
    finger: int


_KINDS = {
    mujoco.mjtGeom.mjGEOM_BOX: "box",
    mujoco.mjtGeom.mjGEOM_SPHERE: "sphere",
    mujoco.mjtGeom.mjGEOM_CAPSULE: "capsule",
    mujoco.mjtGeom.mjGEOM_CYLINDER: "cylinder",
    mujoco.mjtGeom.mjGEOM_ELLIPSOID: "ellipsoid",
    mujoco.mjtGeom.mjGEOM_MESH: "mesh",
}


def _rings(radii: np.ndarray, heights: np.ndarray, n_u: int = _N_U):
    """A surface of revolution about ``z``: ring ``i`` of radius ``radii[i]`` at height
    ``heights[i]``, ``n_u`` points each; quads between consecutive rings."""
    t = np.linspace(0.0, 2.0 * np.pi, n_u, endpoint=False)
    verts = np.concatenate([np.stack([r * np.cos(t), r * np.sin(t), np.full(n_u, z)], -1)
                            for r, z in zip(radii, heights, strict=True)])
    faces = [[i * n_u + k, i * n_u + (k + 1) % n_u, (i + 1) * n_u + (k + 1) % n_u,
              (i + 1) * n_u + k] for i in range(len(radii) - 1) for k in range(n_u)]
    return verts, faces


def _outward(verts: np.ndarray, faces: list) -> list:
    """Faces reordered so that each normal points away from the centroid (convex shapes)."""
    c = verts.mean(axis=0)
    out = []
    for f in faces:
        p = verts[f]
        n = np.cross(p - p.mean(0), np.roll(p, -1, axis=0) - p.mean(0)).sum(axis=0)  # Newell
        out.append(list(f) if np.dot(n, p.mean(0) - c) >= 0 else list(f)[::-1])
    return out


def geom_surface(model: mujoco.MjModel, g: int) -> tuple[str, np.ndarray, list] | None:
    """``(kind, vertices [V, 3] in the geom frame (model units), faces)`` of geom ``g``, or
    ``None`` for a type that is not drawn (plane, height field, SDF)."""
    kind = _KINDS.get(int(model.geom_type[g]))
    s = model.geom_size[g]
    v = np.linspace(0.0, np.pi, _N_V)
    if kind == "box":
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        faces = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4],
                 [1, 5, 7, 3]]
        return kind, signs * s, faces
    if kind in ("sphere", "ellipsoid"):
        verts, faces = _rings(np.sin(v), np.cos(v))
        scale = np.full(3, s[0]) if kind == "sphere" else s
        return kind, verts * scale, _outward(verts * scale, faces)
    if kind == "capsule":
        half = np.concatenate([v[: _N_V // 2 + 1], v[_N_V // 2:]])
        z = np.cos(half) * s[0] + np.where(np.arange(len(half)) <= _N_V // 2, s[1], -s[1])
        verts, faces = _rings(np.sin(half) * s[0], z)
        return kind, verts, _outward(verts, faces)
    if kind == "cylinder":
        verts, faces = _rings(np.array([s[0], s[0]]), np.array([s[1], -s[1]]))
        faces = faces + [list(range(_N_U)), list(range(_N_U, 2 * _N_U))]
        return kind, verts, _outward(verts, faces)
    if kind == "mesh":
        m = int(model.geom_dataid[g])
        va, vn = model.mesh_vertadr[m], model.mesh_vertnum[m]
        fa, fn = model.mesh_faceadr[m], model.mesh_facenum[m]
        return kind, model.mesh_vert[va:va + vn].astype(float), \
            (model.mesh_face[fa:fa + fn]).tolist()
    return None


def posed_geoms(hand, q, model: mujoco.MjModel | None = None) -> list[PosedGeom]:
    """Every collision geom of ``hand``'s model at genome ``q`` [F, J] (rad), as polygons in
    the hand frame (root body), inches. ``model`` defaults to
    :func:`jaxgrasp.physics.model_from_hand` of the hand alone."""
    model = physics.model_from_hand(hand) if model is None else model
    data = physics.posed_data(model, hand, q)
    t, r = physics.root_pose(model, data, hand)
    per_inch = physics.INCH / float(hand.info.model_unit or 1.0)
    out = []
    for g, finger in physics.hand_geoms(model, hand):
        surface = geom_surface(model, g)
        if surface is None:
            continue
        kind, verts, faces = surface
        world = verts @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        out.append(PosedGeom(kind, (world - t) @ r / per_inch, faces, finger))
    return out
