"""Hands read from any MJCF model (MuJoCo compiles it; this module reads the compiled model).

:func:`from_mjcf` turns the serial finger chains under a root body (the palm) into a
:class:`~jaxgrasp.hands.Hand`.  The rules it follows:

* Root: by default the deepest body that is an ancestor of every fingertip; ``root=`` names
  another.  The hand frame is the root body's frame in the zero pose, inches.  Joints above
  the root (a wrist) and every free, ball and slide joint (a mounting) are held fixed, hinge
  and slide joints at 0 clipped into their range, free and ball joints at ``qpos0``; they are
  listed in ``info.fixed_joints`` (free and ball ones with 0.0: their ``qpos0``) and named in
  one warning.
* Fingers: every body under the root that carries hinge joints and has no descendant that
  does (the distal body); the finger is the hinge joints from the root down to it, in model
  order.  ``fingertips=`` names geoms, sites or bodies instead; a body's rigid part (the body
  and its descendants reached without passing a joint) carries its fingertip.  Fingers left
  out are held at 0 clipped into range (listed in ``info.fixed_joints``).
* Collision geoms: geoms that can collide, ``contype | conaffinity != 0`` (a body without any
  falls back to its geoms of group 3, Menagerie's collision group).  MuJoCo's bit masks
  between pairs are not modelled.
* Fingertip: of the distal part's collision geoms, the one whose distal point is farthest from
  the last joint; the fingertip sphere is inscribed at that end: sphere: its centre and
  radius; capsule: the end-cap centre farther from the last joint, the capsule radius;
  cylinder and box: radius ``r`` = the smaller half extent of the end face farthest from the
  last joint, centre ``r`` inside the face centre; mesh: with ``u`` the direction from the
  last joint to the geom centre, the vertices within ``2 r`` of the farthest along ``u``
  (``r`` half the smaller extent of the mesh's cross-section across ``u``), centre ``r``
  behind the farthest vertex on the axis through their mean, radius half the smaller extent
  of their cross-section.  A site gives the centre itself; its radius is its body's rule.
* Chains: with the zero-pose world axes ``a_j``, anchors ``x_j`` (MuJoCo's ``xaxis`` and
  ``xanchor``, root frame) the chain ``p_j = p_{j-1} + T_{j-1} (x_j - x_{j-1})``,
  ``T_j = T_{j-1} rot(a_j, q_j)`` (base rotation identity, base position ``x_0``) is exact
  for any serial chain (product of exponentials); a joint's angle is its ``qpos``.
* Links: link ``j`` (joint ``j`` to joint ``j + 1`` or the fingertip) is a capsule of the
  largest radius among the collision geoms of joint ``j``'s body (the distal link: its rigid
  part): capsule/cylinder/sphere radius, box and mesh (its bounding box): the smaller half
  extent across the box axis most aligned with the link; 0 without geoms; the distal link's is
  at most the fingertip radius.
* Self-collision: link pairs whose bodies MuJoCo never lets collide (the same body, parent
  and child, ``<contact><exclude>``) and pairs whose capsules already overlap in the open
  pose (every joint at 0 clipped into its range; the capsules over-approximate the geoms
  there) are listed in ``info.excluded_links`` and not checked; the ends of links whose
  bodies never collide with the palm bodies (children of the root, excluded pairs) are in
  ``info.palm_exempt_links``, not checked by the palm rule.
* Palm: the collision geoms of the root and of the bodies rigidly attached to it (no joint
  between): a box gives its 6 faces, a capsule, cylinder, sphere or ellipsoid its oriented
  bounding box, a mesh its convex hull (coplanar facets merged; more than 16 planes: its
  bounding box).
* Couplings: an active joint equality ``q1 = c0 + c1 q2`` (linear part) between joints of one
  finger; a fixed tendon over two joints of one finger driven by an actuator (equal split:
  ``c_a q_a = c_b q_b``) or limited to a range narrower than 0.01 (``c_a q_a + c_b q_b`` =
  the range's middle).  The distal joint follows; its range shrinks its source's range.
* Roles: a thumb when exactly one finger's fingertip, body or joint names contain "thumb" or
  a "th" word start (``th_tip``, ``rh_THJ1``); the other fingers, in model order, oppose it.
* Units: the arrays are inches (model lengths times ``model_unit / METRES_PER_INCH``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
import warnings
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxgrasp.hands import Coupling, Finger, FingerRoles, Hand, HandInfo, hand_from_fingers
from jaxgrasp.kinematics import apply_couplings, forward_kinematics
from jaxgrasp.placement import reach_center  # noqa: F401 (re-exported)
from jaxgrasp.units import INCHES_PER_METRE

__all__ = ["from_mjcf", "joint_angles", "joint_mapping", "qpos_of", "reach_center",
           "MAX_PALM_PLANES"]

#: Most half-spaces kept for one mesh palm solid (else its bounding box).
MAX_PALM_PLANES = 16
_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)
_SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = (
    int(getattr(mujoco.mjtGeom, f"mjGEOM_{n}"))
    for n in ("SPHERE", "CAPSULE", "ELLIPSOID", "CYLINDER", "BOX", "MESH"))
_OBJ = mujoco.mjtObj


def _load(path) -> mujoco.MjModel:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"no MJCF file at {path!r}")
    try:
        return mujoco.MjModel.from_xml_path(path)
    except Exception as e:  # mujoco raises ValueError with a multi-line message
        lines = [s.strip() for s in str(e).splitlines() if s.strip()]
        summary = "; ".join(lines[:2]) if lines else type(e).__name__
        what = "a mesh MuJoCo cannot load" if "mesh" in str(e).lower() else "a malformed MJCF"
        raise ValueError(f"cannot compile {path!r} ({what}): {summary}") from None


def _name(m, obj, i) -> str:
    return mujoco.mj_id2name(m, obj, i) or f"{obj.name[6:].lower()}{i}"


def _ancestors(m, b) -> list[int]:
    """Bodies from the world (0) down to ``b``, both included."""
    path = [b]
    while path[-1] != 0:
        path.append(int(m.body_parentid[path[-1]]))
    return path[::-1]


def _joints(m, b) -> list[int]:
    return list(range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]))


def _hinges(m, b) -> list[int]:
    return [j for j in _joints(m, b) if int(m.jnt_type[j]) == _HINGE]


def _children(m) -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {b: [] for b in range(m.nbody)}
    for b in range(1, m.nbody):
        kids[int(m.body_parentid[b])].append(b)
    return kids


def _rigid_part(m, b, kids) -> list[int]:
    """``b`` and its descendants reached without passing a joint."""
    out, todo = [], [b]
    while todo:
        c = todo.pop()
        out.append(c)
        todo.extend(k for k in kids[c] if m.body_jntnum[k] == 0)
    return sorted(out)


def _collision_geoms(m, bodies) -> list[int]:
    out = []
    for b in bodies:
        geoms = list(range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b]))
        hit = [g for g in geoms if m.geom_contype[g] | m.geom_conaffinity[g]]
        out.extend(hit if hit else [g for g in geoms if m.geom_group[g] == 3])
    return out


def _mesh_vertices(m, d, g) -> np.ndarray:
    mid = m.geom_dataid[g]
    v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
    return d.geom_xpos[g] + v @ d.geom_xmat[g].reshape(3, 3).T


def _cross_half(points, u) -> tuple[float, np.ndarray]:
    """Half the smaller extent of ``points [n, 3]`` across direction ``u`` and their mean."""
    c = points.mean(0)
    perp = (points - c) - np.outer((points - c) @ u, u)
    if len(points) < 3:
        return 0.0, c
    _, _, vt = np.linalg.svd(perp, full_matrices=False)
    ext = [np.ptp(perp @ vt[k]) for k in range(2)]
    return 0.5 * float(min(ext)), c


def _tip_of_geom(m, d, g, anchor) -> tuple[np.ndarray, float, float]:
    """``(centre, radius, reach)`` of the fingertip sphere on geom ``g`` (world frame, model
    units); ``reach`` = distance of its distal point from the last joint ``anchor``."""
    t, size = int(m.geom_type[g]), m.geom_size[g]
    pos, rot = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
    if t == _SPHERE:
        c, r = pos, float(size[0])
    elif t in (_CAPSULE, _CYLINDER):
        ends = [pos + s * size[1] * rot[:, 2] for s in (1.0, -1.0)]
        k = int(np.argmax([np.linalg.norm(e - anchor) for e in ends]))
        r = float(size[0])
        c = ends[k]
        if t == _CYLINDER:
            c = c - (1 if k == 0 else -1) * min(r, size[1]) * rot[:, 2]
    elif t in (_BOX, _ELLIPSOID):
        faces = [(pos + s * size[k] * rot[:, k], k, s) for k in range(3) for s in (1.0, -1.0)]
        c, k, s = max(faces, key=lambda f: np.linalg.norm(f[0] - anchor))
        r = float(min(size[i] for i in range(3) if i != k))
        c = c - s * min(r, size[k]) * rot[:, k]
    elif t == _MESH:
        v = _mesh_vertices(m, d, g)
        u = pos - anchor
        if np.linalg.norm(u) < 1e-9:
            u = v[np.argmax(np.linalg.norm(v - anchor, axis=1))] - anchor
        u = u / max(np.linalg.norm(u), 1e-12)
        r_all, _ = _cross_half(v, u)
        s = (v - anchor) @ u
        slab = v[s >= s.max() - 2.0 * r_all]
        r, mid = _cross_half(slab, u)
        if r <= 0.0:
            r = r_all
        c = mid + ((s.max() - r) - (mid - anchor) @ u) * u
    else:
        raise ValueError(f"geom {_name(m, _OBJ.mjOBJ_GEOM, g)!r} of type {t} cannot carry a "
                         "fingertip; name a site with fingertips=")
    return np.asarray(c, float), r, float(np.linalg.norm(c - anchor) + r)


def _tip_of_bodies(m, d, bodies, anchor, what):
    """``(centre, radius, geom)`` of the fingertip on the collision geom of ``bodies``
    whose fingertip reaches farthest from ``anchor``."""
    geoms = _collision_geoms(m, bodies)
    if not geoms:
        raise ValueError(f"{what} has no geom to put a fingertip on; name a site with "
                         "fingertips=")
    tips = [_tip_of_geom(m, d, g, anchor) for g in geoms]
    k = max(range(len(geoms)), key=lambda i: tips[i][2])
    return tips[k][0], tips[k][1], geoms[k]


def _geom_radius(m, d, g, direction) -> float:
    """Capsule radius for geom ``g`` on a link along ``direction`` (world, model units)."""
    t, size = int(m.geom_type[g]), m.geom_size[g]
    if t in (_SPHERE, _CAPSULE, _CYLINDER):
        return float(size[0])
    if t == _MESH or t in (_BOX, _ELLIPSOID):
        half = m.geom_aabb[g, 3:] if t == _MESH else size[:3]
        rot = d.geom_xmat[g].reshape(3, 3)
        if np.linalg.norm(direction) > 1e-9:
            k = int(np.argmax(np.abs(rot.T @ direction)))
        else:
            k = int(np.argmax(half))
        return float(min(half[i] for i in range(3) if i != k))
    return 0.0


def _geom_sides(m, d, g, direction, radius) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Side capsules ``(start, end, radius)`` (world, model units) that fill out box geom
    ``g`` on a link along ``direction`` beyond the link's axis capsule of ``radius``: with
    ``n <= w`` the box's cross-section half-extents, two capsules of radius ``n`` along its
    length, ``w - n`` either side of its centre along ``w`` (they reach its wide side faces;
    none for a square section), and four of radius ``rho = n / 4`` along its long edges,
    inset by ``rho`` on both faces (no edge lies more than ``rho (sqrt 2 - 1)`` outside).
    None for other geoms (a mesh's bounding box is no fair picture of a rounded link), or
    where the axis capsule already holds the whole cross-section.
    """
    if int(m.geom_type[g]) != _BOX or np.linalg.norm(direction) <= 1e-9:
        return []
    half, rot, centre = m.geom_size[g, :3], d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
    k = int(np.argmax(np.abs(rot.T @ direction)))
    narrow, wide = sorted((i for i in range(3) if i != k), key=lambda i: half[i])
    n, w = float(half[narrow]), float(half[wide])
    if math.hypot(n, w) <= 1.02 * radius:
        return []
    along = half[k] * rot[:, k]
    out = []
    if w - n > 0.02 * n:
        out += [(centre + s * (w - n) * rot[:, wide] - along,
                 centre + s * (w - n) * rot[:, wide] + along, n) for s in (1.0, -1.0)]
    rho = 0.25 * n
    for s1 in (1.0, -1.0):
        for s2 in (1.0, -1.0):
            edge = centre + s1 * (n - rho) * rot[:, narrow] + s2 * (w - rho) * rot[:, wide]
            out.append((edge - along, edge + along, rho))
    return out


def _palm_solids(m, d, g) -> list[np.ndarray]:
    """Half-spaces ``[K, 4]`` (world frame, model units) of collision geom ``g``'s solid."""
    t, size = int(m.geom_type[g]), m.geom_size[g]
    pos, rot = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
    if t == _MESH:
        from scipy.spatial import ConvexHull

        hull = ConvexHull(_mesh_vertices(m, d, g))
        eq = hull.equations  # n . x + off <= 0
        planes = np.concatenate([eq[:, :3], -eq[:, 3:]], axis=1)
        keep: list[np.ndarray] = []
        for p in planes:
            if not any(np.dot(p[:3], k[:3]) > 1.0 - 1e-6 and abs(p[3] - k[3]) < 1e-6
                       for k in keep):
                keep.append(p)
        if len(keep) <= MAX_PALM_PLANES:
            return [np.array(keep)]
        half = m.geom_aabb[g, 3:]
        pos = pos + rot @ m.geom_aabb[g, :3]
    elif t == _BOX or t == _ELLIPSOID:
        half = size[:3]
    elif t == _CAPSULE:
        half = np.array([size[0], size[0], size[1] + size[0]])
    elif t == _CYLINDER:
        half = np.array([size[0], size[0], size[1]])
    elif t == _SPHERE:
        half = np.full(3, size[0])
    else:
        return []
    rows = []
    for k in range(3):
        for s in (1.0, -1.0):
            n = s * rot[:, k]
            rows.append(np.concatenate([n, [n @ pos + half[k]]]))
    return [np.array(rows)]


def _thumb_like(names) -> bool:
    return any(re.search(r"thumb|(?:^|[^a-z])th", n.lower()) for n in names if n)


def _resolve_tip(m, name):
    """``(body, site or None, geom or None)`` of a fingertip name."""
    for obj in (_OBJ.mjOBJ_GEOM, _OBJ.mjOBJ_SITE, _OBJ.mjOBJ_BODY):
        i = mujoco.mj_name2id(m, obj, name)
        if i >= 0:
            if obj == _OBJ.mjOBJ_GEOM:
                return int(m.geom_bodyid[i]), None, i
            if obj == _OBJ.mjOBJ_SITE:
                return int(m.site_bodyid[i]), i, None
            return i, None, None
    raise ValueError(f"fingertip {name!r} is no geom, site or body of the model")


def _clip0(m, j) -> float:
    lo, hi = m.jnt_range[j]
    return float(np.clip(0.0, lo, hi)) if m.jnt_limited[j] else 0.0


def _couplings(m, finger_joints, ranges):
    """Couplings ``(finger, joint, source, scale, offset)`` (indices into ``finger_joints``)."""
    where = {jid: (f, k) for f, js in enumerate(finger_joints) for k, jid in enumerate(js)}
    found = {}

    def add(a, b, scale, offset):  # joint a follows joint b
        if a in where and b in where and where[a][0] == where[b][0] and a != b:
            found[a] = (b, float(scale), float(offset))

    for e in range(m.neq):
        if int(m.eq_type[e]) != int(mujoco.mjtEq.mjEQ_JOINT) or not m.eq_active0[e]:
            continue
        j1, j2 = int(m.eq_obj1id[e]), int(m.eq_obj2id[e])
        if j2 < 0:
            continue
        c = m.eq_data[e]
        if np.any(np.abs(c[2:5]) > 0):
            warnings.warn(f"joint equality {e}: only its linear part is used", stacklevel=3)
        y0, x0 = m.qpos0[m.jnt_qposadr[j1]], m.qpos0[m.jnt_qposadr[j2]]
        add(j1, j2, c[1], y0 + c[0] - c[1] * x0)
    driven = {int(m.actuator_trnid[a, 0]) for a in range(m.nu)
              if int(m.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_TENDON)}
    for t in range(m.ntendon):
        adr, num = m.tendon_adr[t], m.tendon_num[t]
        if num != 2 or any(int(m.wrap_type[w]) != int(mujoco.mjtWrap.mjWRAP_JOINT)
                           for w in range(adr, adr + num)):
            continue
        (ja, ca), (jb, cb) = ((int(m.wrap_objid[w]), float(m.wrap_prm[w]))
                              for w in range(adr, adr + num))
        if ja in where and jb in where and where[ja][1] > where[jb][1]:
            (ja, ca), (jb, cb) = (jb, cb), (ja, ca)  # ja proximal: the source
        if ca == 0.0 or cb == 0.0:
            continue
        lo, hi = m.tendon_range[t]
        if t in driven:
            add(jb, ja, ca / cb, 0.0)
        elif m.tendon_limited[t] and hi - lo < 1e-2:
            add(jb, ja, -ca / cb, 0.5 * (lo + hi) / cb)
    out = []
    for a, (b, scale, offset) in found.items():
        seen = {a}
        while b in found and b not in seen:  # a source that follows another joint
            seen.add(b)
            b2, s2, o2 = found[b]
            b, scale, offset = b2, scale * s2, offset + scale * o2
        if b in found:
            raise ValueError("joint couplings form a cycle")
        fa, ka = where[a]
        _, kb = where[b]
        out.append((fa, ka, kb, scale, offset))
    for f, ka, kb, scale, offset in out:
        lo, hi = ranges[f][ka]
        if scale != 0.0:
            a, b = sorted(((lo - offset) / scale, (hi - offset) / scale))
            slo, shi = ranges[f][kb]
            slo, shi = max(slo, a), min(shi, b)
            if slo > shi:
                joint = _name(m, _OBJ.mjOBJ_JOINT, finger_joints[f][ka])
                raise ValueError(f"coupled joint {joint!r} cannot stay in its range")
            ranges[f][kb] = (slo, shi)
        ranges[f][ka] = (0.0, 0.0)
    return out


def from_mjcf(path, fingertips: Sequence[str] | None = None, *, root: str | None = None,
              name: str | None = None) -> Hand:
    """A :class:`~jaxgrasp.hands.Hand` from an MJCF file (the rules in the module docstring).

    Loads of one unchanged file with the same arguments return the same hand (cached per
    process, keyed by the file's path, size and modification time): proving the unreachable
    self-collision pairs takes seconds for a five-finger hand, and a data set builds its
    problem once per object.  The load's warnings are repeated on every call.

    Args:
        path: the MJCF file.
        fingertips: geom, site or body names, one per finger to keep (default: every finger).
        root: the body whose frame is the hand frame (default: the deepest common ancestor of
            the fingertips).
        name: the hand's name (default: the file's stem).

    Returns:
        The hand (inches, radians), ``info`` naming its model, joints and couplings.

    Raises:
        ValueError: a missing or malformed file, a mesh MuJoCo cannot load, a model without
            hinge joints, an unknown name, fewer than two fingertips, a branching finger.
    """
    try:
        st = os.stat(path)
        stamp = (os.fspath(path), os.path.abspath(path), st.st_size, st.st_mtime_ns)
    except (OSError, TypeError):
        stamp = None  # _load says what is wrong with the path
    if stamp is None:
        return _from_mjcf(path, fingertips, root, name)
    tips = None if fingertips is None else tuple(str(t) for t in fingertips)
    hand, said = _cached_load(stamp, tips, root, name)
    for message, category in said:
        warnings.warn(message, category, stacklevel=2)
    return hand


@functools.lru_cache(maxsize=16)
def _cached_load(stamp, fingertips, root, name):
    """``(hand, warnings)`` of one load (``stamp``: the path as given and absolute, the
    file's size and modification time)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        hand = _from_mjcf(stamp[0], fingertips, root, name)
    return hand, tuple((str(w.message), w.category) for w in caught)


def _from_mjcf(path, fingertips, root, name) -> Hand:
    m = _load(path)
    d = mujoco.MjData(m)
    kids = _children(m)
    if not any(int(m.jnt_type[j]) == _HINGE for j in range(m.njnt)):
        raise ValueError(f"{os.fspath(path)!r} has no hinge joints")
    if fingertips is None:
        distal = [b for b in range(1, m.nbody) if _hinges(m, b)
                  and not any(_hinges(m, c) for c in _descendants(kids, b))]
        if root is not None:  # only the fingers below the named root
            rid = mujoco.mj_name2id(m, _OBJ.mjOBJ_BODY, root)
            distal = [b for b in distal if rid in _ancestors(m, b)[:-1]]
        tips = [(b, None, None) for b in distal]
        tip_names = [_name(m, _OBJ.mjOBJ_BODY, b) for b in distal]
    else:
        tip_names = [str(t) for t in fingertips]
        tips = [_resolve_tip(m, t) for t in tip_names]
    if len(tips) < 2:
        raise ValueError(f"a hand needs at least two fingertips, got {len(tips)}")
    paths = [_ancestors(m, b) for b, _, _ in tips]
    if root is None:
        common = 0
        while all(len(p) > common + 1 for p in paths) and len({p[common] for p in paths}) == 1:
            common += 1
        root_id = paths[0][common - 1]
    else:
        root_id = mujoco.mj_name2id(m, _OBJ.mjOBJ_BODY, root)
        if root_id < 0:
            raise ValueError(f"root {root!r} is no body of the model")
    finger_joints, finger_bodies = [], []
    for (b, _, _), p, tname in zip(tips, paths, tip_names, strict=True):
        if root_id not in p or p[-1] == root_id:
            raise ValueError(f"fingertip {tname!r} is not below the root body")
        below = p[p.index(root_id) + 1:]
        js = [j for c in below for j in _hinges(m, c)]
        if not js:
            raise ValueError(f"fingertip {tname!r} has no hinge joint below the root")
        finger_joints.append(js)
        finger_bodies.append(b)
    shared = set()
    for i in range(len(finger_joints)):
        for k in range(i):
            shared |= set(finger_joints[i]) & set(finger_joints[k])
    if shared:
        names = sorted(_name(m, _OBJ.mjOBJ_JOINT, j) for j in shared)
        raise ValueError(f"fingers share joints {names}; name a root below them or fewer "
                         "fingertips")
    searched = {j for js in finger_joints for j in js}

    # zero pose: searched joints at 0, the others held
    qpos = m.qpos0.copy()
    fixed, mounts = [], []
    for j in range(m.njnt):
        a = m.jnt_qposadr[j]
        if j in searched:
            qpos[a] = 0.0
        elif int(m.jnt_type[j]) in (_HINGE, _SLIDE):
            qpos[a] = _clip0(m, j)
            fixed.append((_name(m, _OBJ.mjOBJ_JOINT, j), float(qpos[a])))
        else:
            fixed.append((_name(m, _OBJ.mjOBJ_JOINT, j), 0.0))
            mounts.append(fixed[-1][0])
    in_fingers = set()
    for js in finger_joints:
        in_fingers |= set(js)
    above = [n for n, _ in fixed if n not in mounts
             and m.jnt_bodyid[mujoco.mj_name2id(m, _OBJ.mjOBJ_JOINT, n)] in
             _ancestors(m, root_id)]
    if above or mounts:
        warnings.warn(f"held fixed: {', '.join(above + mounts)} (joints above the root body "
                      f"{_name(m, _OBJ.mjOBJ_BODY, root_id)!r} and mountings)", stacklevel=2)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    r0, p0 = d.xmat[root_id].reshape(3, 3), d.xpos[root_id].copy()
    scale = float(INCHES_PER_METRE) * 1.0
    to_root = lambda x: (np.asarray(x) - p0) @ r0 * scale  # noqa: E731  (rows: R^T (x - p0))
    dir_root = lambda v: np.asarray(v) @ r0  # noqa: E731

    fingers, ranges, link_bodies = [], [], []
    for (b, site, geom), js, tname in zip(tips, finger_joints, tip_names, strict=True):
        anchor = d.xanchor[js[-1]]
        part = _rigid_part(m, b, kids)
        if geom is not None:
            c, r, _ = _tip_of_geom(m, d, geom, anchor)
        else:
            c, r, geom = _tip_of_bodies(m, d, part, anchor, f"fingertip {tname!r}")
            if site is not None:
                c = d.site_xpos[site]
        anchors = [d.xanchor[j] for j in js]
        ends = anchors[1:] + [c]
        radii, sides = [], []  # sides: per link [(start, end, radius)], link frame
        for k, j in enumerate(js):
            bj = int(m.jnt_bodyid[j])
            bodies = [bj] if k < len(js) - 1 else sorted(set(part) | {bj})
            direction = ends[k] - anchors[k]
            geoms = _collision_geoms(m, bodies)
            rk = max([_geom_radius(m, d, g, direction) for g in geoms], default=0.0)
            radii.append(min(rk, r) if k == len(js) - 1 else rk)
            sides.append([(to_root(a) - to_root(anchors[k]), to_root(b) - to_root(anchors[k]),
                           rs * scale) for g in geoms
                          for a, b, rs in _geom_sides(m, d, g, direction, radii[-1])
                          if g != geom])  # the fingertip's geom is the fingertip sphere
        s_max = max(len(sd) for sd in sides)
        side_array, side_radius = np.zeros((len(js), s_max, 2, 3)), np.zeros((len(js), s_max))
        for k, sd in enumerate(sides):
            for i, (a, b, rs) in enumerate(sd):
                side_array[k, i], side_radius[k, i] = (a, b), rs
        x = [to_root(a) for a in anchors]
        fingers.append(Finger(
            base_position=x[0],
            joint_axes=[dir_root(d.xaxis[j]) for j in js],
            joint_offsets=[np.zeros(3)] + [x[k] - x[k - 1] for k in range(1, len(x))],
            tip_offset=to_root(c) - x[-1],
            lower=[m.jnt_range[j][0] if m.jnt_limited[j] else -np.pi for j in js],
            upper=[m.jnt_range[j][1] if m.jnt_limited[j] else np.pi for j in js],
            link_radius=np.asarray(radii) * scale,
            fingertip_radius=r * scale,
            link_sides=side_array if s_max else None,
            link_side_radius=side_radius if s_max else None))
        ranges.append([(float(lo), float(hi)) for lo, hi in
                       zip(fingers[-1].lower, fingers[-1].upper, strict=True)])
        link_bodies.append([int(m.jnt_bodyid[j]) for j in js])
    couplings = _couplings(m, finger_joints, ranges)
    fingers = [fg._replace(lower=[lo for lo, _ in rg], upper=[hi for _, hi in rg])
               for fg, rg in zip(fingers, ranges, strict=True)]

    # padding: hand_from_fingers pads shorter fingers at their start
    j_max = max(len(js) for js in finger_joints)
    pad = [j_max - len(js) for js in finger_joints]
    joint_names = tuple((None,) * p + tuple(_name(m, _OBJ.mjOBJ_JOINT, j) for j in js)
                        for p, js in zip(pad, finger_joints, strict=True))
    couplings = tuple(Coupling(f, ka + pad[f], kb + pad[f], s, o)
                      for f, ka, kb, s, o in couplings)
    excluded = _excluded_links(m, link_bodies, pad, j_max)
    palm_bodies = _rigid_part(m, root_id, kids)
    exempt = _palm_exempt(m, link_bodies, pad, j_max, palm_bodies)

    # palm: root and bodies rigidly attached to it
    solids = []
    for g in _collision_geoms(m, palm_bodies):
        for s in _palm_solids(m, d, g):
            n = dir_root(s[:, :3])
            off = s[:, 3] - s[:, :3] @ p0
            solids.append(np.concatenate([n, off[:, None] * scale], axis=1))
    k_max = max((len(s) for s in solids), default=1)
    palm = np.array([np.concatenate([s, np.tile([[0.0, 0.0, 0.0, -1.0]],
                                                (k_max - len(s), 1))]) for s in solids])
    palm = palm.reshape(-1, k_max, 4)

    # roles
    thumbs = [f for f, (js, tname, b) in enumerate(zip(finger_joints, tip_names,
                                                       finger_bodies, strict=True))
              if _thumb_like([tname, _name(m, _OBJ.mjOBJ_BODY, b)]
                             + [_name(m, _OBJ.mjOBJ_JOINT, j) for j in js])]
    roles = None
    if len(thumbs) == 1 and len(fingers) >= 3:
        roles = FingerRoles(thumb=thumbs[0],
                            fingers=tuple(f for f in range(len(fingers)) if f != thumbs[0]))
    info = HandInfo(
        name=name or os.path.splitext(os.path.basename(os.fspath(path)))[0],
        model_path=os.path.abspath(os.fspath(path)),
        root_body=_name(m, _OBJ.mjOBJ_BODY, root_id),
        joint_names=joint_names,
        fingertip_names=tuple(tip_names),
        couplings=couplings,
        fixed_joints=tuple(fixed),
        model_unit=1.0,
        excluded_links=excluded,
        palm_exempt_links=exempt)
    hand = hand_from_fingers(fingers, palm_planes=palm, roles=roles)._replace(info=info)
    overlap = _open_pose_overlaps(hand)
    if overlap:
        info = dataclasses.replace(info, excluded_links=tuple(sorted(set(excluded) | overlap)))
        hand = hand._replace(info=info)
    return hand._replace(info=dataclasses.replace(info,
                                                  unreachable_pairs=_unreachable(hand)))


def _unreachable(hand: Hand) -> tuple[tuple[str, int, int], ...]:
    """The checked self-collision pairs no in-range genome brings together
    (:func:`jaxgrasp.reach.unreachable_pairs`): a model hand has many pairs of far-apart
    bodies, and each checked pair costs every fitness evaluation."""
    from jaxgrasp.reach import unreachable_pairs
    from jaxgrasp.rules import collision_pairs, covered_tips, static_link_lengths

    f, j = hand.lower.shape
    pairs = collision_pairs(f, j, static_link_lengths(hand), frozenset(hand.info.excluded_links),
                            covered=covered_tips(hand))
    return unreachable_pairs(hand, *pairs)


def _open_pose_overlaps(hand: Hand) -> set[tuple[int, int]]:
    """Link pairs (flat indices) whose capsules overlap in the open pose (every joint at 0
    clipped into its range): the capsules over-approximate the model's geoms there."""
    from jaxgrasp.geometry import point_segment_distance2, segment_distance2
    from jaxgrasp.hands import fingertip_radii, link_radii
    from jaxgrasp.rules import collision_pairs, static_link_lengths

    f, j = hand.lower.shape
    q = jnp.clip(jnp.zeros(hand.lower.shape), hand.lower, hand.upper)
    kin = jax.tree.map(np.asarray, forward_kinematics(hand, q))
    s, e, t = kin.segment_starts, kin.segment_ends, kin.fingertips
    lr, rt = np.asarray(link_radii(hand)), np.asarray(fingertip_radii(hand))
    seg, tip_seg, _ = collision_pairs(f, j, static_link_lengths(hand),
                                      frozenset(hand.info.excluded_links))
    out = set()
    for u, v in seg:
        (fu, ju), (fv, jv) = divmod(u, j), divmod(v, j)
        d2 = float(segment_distance2(s[fu, ju], e[fu, ju], s[fv, jv], e[fv, jv]))
        if d2 < (lr[fu, ju] + lr[fv, jv]) ** 2:
            out.add((u, v))
    for fu, v in tip_seg:
        fv, jv = divmod(v, j)
        d2 = float(point_segment_distance2(t[fu], s[fv, jv], e[fv, jv]))
        if d2 < (rt[fu] + lr[fv, jv]) ** 2:
            u = fu * j + j - 1
            out.add((min(u, v), max(u, v)))
    return out


def _descendants(kids, b) -> list[int]:
    out, todo = [], list(kids[b])
    while todo:
        c = todo.pop()
        out.append(c)
        todo.extend(kids[c])
    return out


def _excluded_links(m, link_bodies, pad, j_max):
    """Flat link pairs ``(u, v)``, ``u = f J + j``, whose bodies MuJoCo never lets collide:
    the same body, parent and child (unless the model disables that filter) or a
    ``<contact><exclude>`` pair."""
    pairs = {(int(s >> 16), int(s & 0xFFFF)) for s in m.exclude_signature}
    pairs |= {(b, a) for a, b in pairs}
    parent = not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
    links = []
    for f, bodies in enumerate(link_bodies):
        for k, b in enumerate(bodies):
            links.append((f * j_max + pad[f] + k, b))
    out = set()
    for i, (u, bu) in enumerate(links):
        for v, bv in links[i + 1:]:
            related = bu == bv or (parent and (m.body_parentid[bu] == bv
                                               or m.body_parentid[bv] == bu))
            if related or (bu, bv) in pairs:
                out.add((min(u, v), max(u, v)))
    return tuple(sorted(out))


@functools.lru_cache(maxsize=8)
def _model(path: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(path)


def _palm_exempt(m, link_bodies, pad, j_max, palm_bodies):
    """Flat links ``u = f J + j`` whose body MuJoCo never lets collide with a palm body."""
    pairs = {(int(s >> 16), int(s & 0xFFFF)) for s in m.exclude_signature}
    pairs |= {(b, a) for a, b in pairs}
    parent = not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
    out = []
    for f, bodies in enumerate(link_bodies):
        for k, b in enumerate(bodies):
            never = all((b, p) in pairs or (parent and m.body_parentid[b] == p)
                        for p in palm_bodies)
            if never:
                out.append(f * j_max + pad[f] + k)
    return tuple(out)


def joint_angles(hand: Hand, q) -> jax.Array:
    """``[F, J]`` the angles the model's joints take for genome ``q [F, J]`` (couplings
    applied), rad."""
    q = jnp.reshape(jnp.asarray(q, hand.lower.dtype), hand.lower.shape)
    return apply_couplings(hand, q)


def joint_mapping(hand: Hand, q) -> dict[str, float]:
    """Every hinge (and held slide) joint's MJCF name -> its value for genome ``q [F, J]``:
    searched and coupled joints from ``q``, held joints at their fixed value (rad; slide joints
    in model units).  Free and ball joints (held at ``qpos0``) are left out."""
    angles = np.asarray(joint_angles(hand, q), np.float64)
    out = {}
    for f, names in enumerate(hand.info.joint_names):
        for j, n in enumerate(names):
            if n is not None:
                out[n] = float(angles[f, j])
    model = _model(hand.info.model_path) if hand.info.model_path else None
    for n, v in hand.info.fixed_joints:
        if model is not None:
            jid = mujoco.mj_name2id(model, _OBJ.mjOBJ_JOINT, n)
            if jid >= 0 and int(model.jnt_type[jid]) not in (_HINGE, _SLIDE):
                continue
        out.setdefault(n, float(v))
    return out


def qpos_of(model: mujoco.MjModel, hand: Hand, q) -> np.ndarray:
    """``[nq]`` the model's ``qpos`` for genome ``q``: :func:`joint_mapping`'s joints set, the
    rest (free and ball joints) at ``qpos0``."""
    qpos = model.qpos0.copy()
    for n, v in joint_mapping(hand, q).items():
        jid = mujoco.mj_name2id(model, _OBJ.mjOBJ_JOINT, n)
        if jid >= 0:
            qpos[model.jnt_qposadr[jid]] = v
    return qpos
