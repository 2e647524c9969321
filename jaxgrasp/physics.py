"""MuJoCo physics for jaxgrasp: an MJCF model of the hand and the object, and a
DexGraspBench-style hold test in CPU MuJoCo.

Units: jaxgrasp works in inches; MuJoCo works in metres. Everything this module takes or
returns through its public API is in **inches and radians** unless a name says otherwise
(``*_m`` metres, ``*_mm`` millimetres, ``*_deg`` degrees). The conversion happens only when
the MJCF text is written (``INCH`` metres per inch, :mod:`jaxgrasp.units`) and when MuJoCo
quantities are read back.  The object comes in through its
:meth:`~jaxgrasp.objects.Box.geometry` (a box today).

The MJCF mirrors the ``Hand`` contract of docs/DESIGN.md exactly: the world frame is the hand
frame; each finger is a chain of bodies, body ``j`` placed at ``joint_offsets[j]`` in body
``j-1`` (the finger base body for ``j = 0``) with no rotation of its own, carrying a hinge about
``joint_axes[j]``; so body ``j``'s orientation is ``R_{j-1} rot(axis_j, q_j)``, the chain of
``kinematics.forward_kinematics``. Link ``j`` is a capsule of its ``link_radius`` from joint
``j`` to joint ``j+1`` (to the fingertip centre for the last link); a zero-length link becomes
a sphere of that radius; the fingertip is a sphere of its ``fingertip_radius``. See
docs/physics.md.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
from collections.abc import Sequence
from typing import Any, NamedTuple

import mujoco
import numpy as np

from jaxgrasp.units import METRES_PER_INCH

__all__ = [
    "INCH",
    "OBJECT_BODY",
    "DIRECTIONS",
    "ValidationConfig",
    "DirectionResult",
    "ValidationResult",
    "hand_mjcf",
    "model_from",
    "mujoco_positions",
    "check_positions",
    "squeeze_targets",
    "validate_grasp",
    "validate_many",
]

INCH = METRES_PER_INCH  # metres per inch
OBJECT_BODY = "object"
DIRECTIONS = ("+x", "-x", "+y", "-y", "+z", "-z")
_DIR_VECTORS = {
    "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
}
_MIN_LINK = 1e-6  # in; shorter links are modelled as spheres


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class ValidationConfig:
    """Protocol parameters (DexGraspBench values unless noted; see docs/physics.md)."""

    timestep: float = 0.004                 # s
    impratio: float = 10.0
    friction: tuple[float, float] = (0.6, 0.02)   # sliding, torsional (condim 4)
    object_mass: float = 0.1                # kg
    # "stiff hand contacts": solref time constant 2*timestep (the smallest MuJoCo accepts
    # without its safety clamp), damping ratio 1; hard solimp.
    solref: tuple[float, float] = (0.008, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.0001, 0.5, 2.0)
    kp: float = 5.0                         # N m / rad, position actuators (DexGraspBench kp 5)
    joint_damping: float = 0.3              # N m s / rad (treated implicitly by implicitfast)
    armature: float = 0.005                 # kg m^2, keeps kp stable at dt = 4 ms
    pregrasp_distance: float = 0.25         # in, fingertips start this far back from the grasp
    squeeze_depth: float = 0.2              # in, fingertip target travel towards the object
    squeeze_waypoints: int = 10
    squeeze_substeps: int = 10
    force_per_mass: float = 10.0            # N/kg: force = 10 * m  (1 N for 0.1 kg)
    force_duration: float = 2.0             # s per direction
    # DexGraspBench checks the object pose every 50 steps (0.2 s) while the force acts and
    # fails at the first check out of bounds: a direction passes only if all
    # ``force_checks`` evenly spaced checks are within the limits
    force_checks: int = 10
    max_displacement_m: float = 0.02        # pass if displacement <  2 cm ...
    max_rotation_deg: float = 15.0          # ... and rotation < 15 deg, in every direction
    contact_tolerance: float = 0.02         # in; a finger is "in contact" within this gap

    def replace(self, **kw) -> ValidationConfig:
        return dataclasses.replace(self, **kw)


class DirectionResult(NamedTuple):
    passed: bool
    displacement: float   # m, largest object-centre displacement from the grasp pose
    rotation: float       # deg, largest object rotation angle from the grasp pose
    # (both over the ``force_checks`` checks while the force acts)


@dataclasses.dataclass
class ValidationResult:
    success: bool
    directions: dict[str, DirectionResult]
    max_penetration: float            # in, hand-object, at the grasp pose (before squeeze)
    max_penetration_squeezed: float   # in, hand-object, after the squeeze
    hand_hand_penetration: float      # in, between different fingers, at the grasp pose
    fingers_in_contact: int           # fingers touching the object after the squeeze
    fingers_in_contact_grasp: int     # ... at the grasp pose
    squeeze_displacement: float       # m, object motion caused by the squeeze alone
    squeeze_targets: list[list[float]]  # rad, the position-actuator targets used
    stable: bool = True               # False if MuJoCo reported a numerical problem

    def to_dict(self) -> dict[str, Any]:
        return {
            "success": bool(self.success),
            "directions": {
                k: {"passed": bool(v.passed), "displacement": float(v.displacement),
                    "rotation": float(v.rotation)}
                for k, v in self.directions.items()
            },
            "max_penetration": float(self.max_penetration),
            "max_penetration_mm": float(self.max_penetration) * INCH * 1000.0,
            "max_penetration_squeezed": float(self.max_penetration_squeezed),
            "hand_hand_penetration": float(self.hand_hand_penetration),
            "fingers_in_contact": int(self.fingers_in_contact),
            "fingers_in_contact_grasp": int(self.fingers_in_contact_grasp),
            "squeeze_displacement": float(self.squeeze_displacement),
            "squeeze_targets": [[float(a) for a in row] for row in self.squeeze_targets],
            "stable": bool(self.stable),
            "units": {"displacement": "m", "rotation": "deg", "max_penetration": "in",
                      "hand_hand_penetration": "in", "squeeze_displacement": "m",
                      "squeeze_targets": "rad"},
        }

    def verdict(self) -> str:
        failed = [k for k, v in self.directions.items() if not v.passed]
        worst_d = max(v.displacement for v in self.directions.values())
        worst_r = max(v.rotation for v in self.directions.values())
        head = "HOLDS" if self.success else "FAILS"
        tail = "" if self.success else f", failed {','.join(failed) or 'none'}"
        if not self.stable:
            tail += ", simulation unstable"
        return (f"{head}: {6 - len(failed)}/6 directions pass (worst displacement "
                f"{worst_d * 100:.2f} cm, worst rotation {worst_r:.1f} deg{tail}); "
                f"fingers in contact {self.fingers_in_contact}; max penetration "
                f"{self.max_penetration:.4f} in ({self.max_penetration * INCH * 1000:.2f} mm)")


# ----------------------------------------------------------------------------- helpers


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _hand_arrays(hand) -> dict[str, np.ndarray]:
    """The Hand's array fields as float64 numpy arrays, radii at full shape
    (``link_radius [F, J]``, ``fingertip_radius [F]``)."""
    names = ("base_positions", "base_rotations", "joint_axes", "joint_offsets", "tip_offset",
             "lower", "upper", "link_radius", "fingertip_radius")
    h = {n: _np(getattr(hand, n)) for n in names}
    h["link_radius"] = np.broadcast_to(h["link_radius"], h["lower"].shape)
    h["fingertip_radius"] = np.broadcast_to(h["fingertip_radius"], h["lower"].shape[:1])
    return h


def _box_arrays(obj) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(size [3] in, position [3] in, rotation [3, 3]) of an object whose
    :meth:`~jaxgrasp.objects.Box.geometry` is a box."""
    geom = obj.geometry()
    if geom.kind != "box":
        raise ValueError(f"the hold test simulates boxes, got a {geom.kind}")
    return _np(geom.dims["size"]).reshape(3), _np(geom.position), _np(geom.rotation)


def _quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=np.float64).reshape(9))
    return q


def _f(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.ravel(values))


def _rotation_angle_deg(q1: np.ndarray, q2: np.ndarray) -> float:
    d = abs(float(np.dot(q1, q2)) / (np.linalg.norm(q1) * np.linalg.norm(q2)))
    return math.degrees(2.0 * math.acos(min(1.0, d)))


# ----------------------------------------------------------------------------- MJCF


def hand_mjcf(hand, box=None, *, q=None, free_object: bool = True,
              config: ValidationConfig | None = None, name: str = "jaxgrasp") -> str:
    """MJCF text for ``hand`` (and ``box``, if given), in metres.

    ``q`` [F, J] (rad) sets the initial joint angles (``qpos0``) and the actuator targets of
    the keyframe ``grasp``. ``free_object`` gives the box a free joint (for simulation);
    otherwise the box is fixed in the world (for collision queries). Bodies are named
    ``f{i}_base``, ``f{i}_link{j}``, ``object``; joints/actuators ``f{i}_j{j}``; geoms
    ``f{i}_link{j}``, ``f{i}_tip``, ``object``. Contacts within one finger are excluded, so
    hand-hand contacts are between different fingers only.
    """
    cfg = config or ValidationConfig()
    h = _hand_arrays(hand)
    F, J = h["lower"].shape
    q0 = None if q is None else _np(q).reshape(F, J)
    sl, st = cfg.friction
    L = []
    a = L.append
    a(f'<mujoco model="{name}">')
    a('  <compiler angle="radian" autolimits="true"/>')
    a(f'  <option timestep="{cfg.timestep}" integrator="implicitfast" gravity="0 0 0" '
      f'cone="elliptic" impratio="{cfg.impratio}"/>')
    a('  <default>')
    a(f'    <geom condim="4" friction="{sl} {st} 0.0001" solref="{_f(cfg.solref)}" '
      f'solimp="{_f(cfg.solimp)}" contype="1" conaffinity="1" density="1000"/>')
    a(f'    <joint type="hinge" damping="{cfg.joint_damping}" armature="{cfg.armature}" '
      f'limited="true"/>')
    a('  </default>')
    a('  <worldbody>')
    a('    <body name="hand">')
    for i in range(F):
        r_tip = float(h["fingertip_radius"][i]) * INCH
        a(f'      <body name="f{i}_base" pos="{_f(h["base_positions"][i] * INCH)}" '
          f'quat="{_f(_quat(h["base_rotations"][i]))}">')
        indent = "        "
        for j in range(J):
            end = h["joint_offsets"][i, j + 1] if j + 1 < J else h["tip_offset"][i]
            r_link = float(h["link_radius"][i, j]) * INCH
            a(f'{indent}<body name="f{i}_link{j}" pos="{_f(h["joint_offsets"][i, j] * INCH)}">')
            axis = h["joint_axes"][i, j] / np.linalg.norm(h["joint_axes"][i, j])
            a(f'{indent}  <joint name="f{i}_j{j}" axis="{_f(axis)}" '
              f'range="{_f([h["lower"][i, j], h["upper"][i, j]])}"/>')
            if np.linalg.norm(end) > _MIN_LINK:
                a(f'{indent}  <geom name="f{i}_link{j}" type="capsule" '
                  f'fromto="0 0 0 {_f(end * INCH)}" size="{r_link:.10g}"/>')
            else:
                a(f'{indent}  <geom name="f{i}_link{j}" type="sphere" size="{r_link:.10g}"/>')
            if j == J - 1:
                a(f'{indent}  <geom name="f{i}_tip" type="sphere" pos="{_f(end * INCH)}" '
                  f'size="{r_tip:.10g}"/>')
            indent += "  "
        for _ in range(J):
            indent = indent[:-2]
            a(f"{indent}</body>")
        a("      </body>")
    a("    </body>")
    if box is not None:
        size, pos, rot = _box_arrays(box)
        a(f'    <body name="{OBJECT_BODY}" pos="{_f(pos * INCH)}" quat="{_f(_quat(rot))}">')
        if free_object:
            a('      <freejoint name="object_free"/>')
        a(f'      <geom name="{OBJECT_BODY}" type="box" size="{_f(size / 2 * INCH)}" '
          f'mass="{cfg.object_mass}"/>')
        a("    </body>")
    a("  </worldbody>")
    a("  <contact>")
    for i in range(F):
        for j in range(J):
            for k in range(j + 1, J):
                a(f'    <exclude body1="f{i}_link{j}" body2="f{i}_link{k}"/>')
    a("  </contact>")
    a("  <actuator>")
    for i in range(F):
        for j in range(J):
            a(f'    <position name="f{i}_j{j}" joint="f{i}_j{j}" kp="{cfg.kp}" '
              f'ctrlrange="{_f([h["lower"][i, j], h["upper"][i, j]])}"/>')
    a("  </actuator>")
    if q0 is not None:
        # keyframe "grasp": hand at q, object (if free) at its pose; ctrl = q
        qpos = [float(v) for v in q0.ravel()]
        if box is not None and free_object:
            size, pos, rot = _box_arrays(box)
            qpos += list(pos * INCH) + list(_quat(rot))
        a("  <keyframe>")
        a(f'    <key name="grasp" qpos="{_f(qpos)}" ctrl="{_f(q0.ravel())}"/>')
        a("  </keyframe>")
    a("</mujoco>")
    return "\n".join(L) + "\n"


def model_from(hand, box=None, *, free_object: bool = True,
               config: ValidationConfig | None = None) -> mujoco.MjModel:
    """Compiled ``mujoco.MjModel`` of :func:`hand_mjcf`."""
    return mujoco.MjModel.from_xml_string(
        hand_mjcf(hand, box, free_object=free_object, config=config))


class _Index(NamedTuple):
    """Name-based look-ups into a model made by :func:`hand_mjcf`."""

    F: int
    J: int
    qadr: np.ndarray      # [F, J] qpos address of joint (f, j)
    dadr: np.ndarray      # [F, J] dof address of joint (f, j)
    act: np.ndarray       # [F, J] actuator id
    link_geom: np.ndarray  # [F, J] geom id of link (f, j)
    tip_geom: np.ndarray   # [F] geom id of the fingertip sphere
    tip_body: np.ndarray   # [F] body id carrying the fingertip
    geom_finger: np.ndarray  # [ngeom] finger of each geom, -1 for non-hand geoms
    obj_geom: int         # -1 if no object
    obj_body: int
    obj_qadr: int         # -1 if the object has no free joint


def _index(model: mujoco.MjModel) -> _Index:
    F = J = 0
    while mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"f{F}_base") >= 0:
        F += 1
    while mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"f0_j{J}") >= 0:
        J += 1
    nid = lambda t, n: mujoco.mj_name2id(model, t, n)
    jid = np.array([[nid(mujoco.mjtObj.mjOBJ_JOINT, f"f{i}_j{j}") for j in range(J)]
                    for i in range(F)])
    link = np.array([[nid(mujoco.mjtObj.mjOBJ_GEOM, f"f{i}_link{j}") for j in range(J)]
                     for i in range(F)])
    tip = np.array([nid(mujoco.mjtObj.mjOBJ_GEOM, f"f{i}_tip") for i in range(F)])
    gf = -np.ones(model.ngeom, dtype=int)
    for i in range(F):
        gf[link[i]] = i
        gf[tip[i]] = i
    obj_geom = nid(mujoco.mjtObj.mjOBJ_GEOM, OBJECT_BODY)
    obj_body = nid(mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY)
    fj = nid(mujoco.mjtObj.mjOBJ_JOINT, "object_free")
    return _Index(
        F=F, J=J, qadr=model.jnt_qposadr[jid], dadr=model.jnt_dofadr[jid],
        act=np.array([[nid(mujoco.mjtObj.mjOBJ_ACTUATOR, f"f{i}_j{j}") for j in range(J)]
                      for i in range(F)]),
        link_geom=link, tip_geom=tip, tip_body=model.geom_bodyid[tip], geom_finger=gf,
        obj_geom=obj_geom, obj_body=obj_body,
        obj_qadr=int(model.jnt_qposadr[fj]) if fj >= 0 else -1,
    )


def _set_hand(model, data, idx: _Index, q: np.ndarray) -> None:
    data.qpos[idx.qadr.ravel()] = q.ravel()


# ----------------------------------------------------------------------------- positions


def mujoco_positions(hand, q, box=None) -> dict[str, np.ndarray]:
    """Positions (inches, hand frame) that MuJoCo computes for joint angles ``q`` [F, J]:
    ``joint_positions`` [F, J, 3], ``fingertips`` [F, 3], ``segment_starts``/``segment_ends``
    [F, J, 3] (capsule axis end points), ``distal_directions`` [F, 3], and with a box
    ``object_position`` [3], ``object_rotation`` [3, 3]."""
    model = model_from(hand, box, free_object=False)
    data = mujoco.MjData(model)
    idx = _index(model)
    q = _np(q).reshape(idx.F, idx.J)
    _set_hand(model, data, idx, q)
    mujoco.mj_kinematics(model, data)
    jid = np.array([[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"f{i}_j{j}")
                     for j in range(idx.J)] for i in range(idx.F)])
    joints = data.xanchor[jid] / INCH
    tips = data.geom_xpos[idx.tip_geom] / INCH
    starts = np.empty((idx.F, idx.J, 3))
    ends = np.empty((idx.F, idx.J, 3))
    for i in range(idx.F):
        for j in range(idx.J):
            g = idx.link_geom[i, j]
            c = data.geom_xpos[g]
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
                half = model.geom_size[g, 1] * data.geom_xmat[g].reshape(3, 3)[:, 2]
                a, b = c - half, c + half
                # the capsule's z axis sign is MuJoCo's choice: the start is the end point
                # nearer the joint (its body origin)
                o = data.xpos[model.geom_bodyid[g]]
                if np.linalg.norm(a - o) > np.linalg.norm(b - o):
                    a, b = b, a
                starts[i, j], ends[i, j] = a, b
            else:
                starts[i, j] = ends[i, j] = c
    starts /= INCH
    ends /= INCH
    d = tips - joints[:, -1]
    out = {"joint_positions": joints, "fingertips": tips, "segment_starts": starts,
           "segment_ends": ends,
           "distal_directions": d / np.linalg.norm(d, axis=-1, keepdims=True)}
    if box is not None:
        out["object_position"] = data.geom_xpos[idx.obj_geom] / INCH
        out["object_rotation"] = data.geom_xmat[idx.obj_geom].reshape(3, 3).copy()
    return out


def check_positions(hand, q, box=None) -> dict[str, float]:
    """Largest |MuJoCo - jaxgrasp| difference (inches; rotation: matrix entries) of every
    position jaxgrasp's kinematics computes, for joint angles ``q`` [F, J] (or [N, F, J])."""
    from jaxgrasp.kinematics import forward_kinematics

    qs = _np(q)
    qs = qs[None] if qs.ndim == 2 else qs
    err: dict[str, float] = {}
    for qi in qs:
        mj = mujoco_positions(hand, qi, box)
        kin = forward_kinematics(hand, qi.astype(np.float32))
        for name in ("joint_positions", "fingertips", "segment_starts", "segment_ends",
                     "distal_directions"):
            e = float(np.max(np.abs(mj[name] - _np(getattr(kin, name)))))
            err[name] = max(err.get(name, 0.0), e)
        if box is not None:
            _, pos, rot = _box_arrays(box)
            err["object_position"] = float(np.max(np.abs(mj["object_position"] - pos)))
            err["object_rotation"] = float(np.max(np.abs(mj["object_rotation"] - rot)))
    return err


# ----------------------------------------------------------------------------- contacts (CPU)


def _contacts(model, data, idx: _Index) -> tuple[float, float, set[int]]:
    """(max hand-object penetration m, max hand-hand penetration m, fingers with a contact
    on the object) from data.contact."""
    ho = hh = 0.0
    fingers: set[int] = set()
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        f1, f2 = idx.geom_finger[g1], idx.geom_finger[g2]
        if idx.obj_geom in (g1, g2) and max(f1, f2) >= 0:
            ho = max(ho, -c.dist)
            fingers.add(int(max(f1, f2)))
        elif f1 >= 0 and f2 >= 0:
            hh = max(hh, -c.dist)
    return ho, hh, fingers


def _fingers_near(model, data, idx: _Index, tol_m: float) -> int:
    """Number of fingers with some geom within ``tol_m`` of the object (mj_geomDistance)."""
    n = 0
    for i in range(idx.F):
        geoms = [*idx.link_geom[i], idx.tip_geom[i]]
        dmin = min(mujoco.mj_geomDistance(model, data, int(g), idx.obj_geom, tol_m + 0.01,
                                          None) for g in geoms)
        n += dmin <= tol_m
    return n


# ----------------------------------------------------------------------------- squeeze


def _box_direction(center: np.ndarray, size_m: np.ndarray, pos_m: np.ndarray,
                   rot: np.ndarray) -> np.ndarray:
    """Unit vector (world) from a point towards the box: to the closest surface point when
    outside, opposite to the nearest face's outward normal when inside."""
    local = rot.T @ (center - pos_m)
    half = size_m / 2
    clamped = np.clip(local, -half, half)
    diff = clamped - local
    if np.linalg.norm(diff) > 1e-12:
        d = diff / np.linalg.norm(diff)
    else:  # inside: push along the inward normal of the nearest face
        k = int(np.argmin(half - np.abs(local)))
        d = np.zeros(3)
        d[k] = -np.sign(local[k]) if local[k] != 0 else -1.0
    return rot @ d


def squeeze_targets(model, data, idx: _Index, q: np.ndarray, box_m, depth_m: float,
                    damping: float = 1e-3) -> np.ndarray:
    """Joint targets [F, J]: for each finger, the joint step that moves the fingertip centre
    ``depth_m`` towards the object (damped least squares on the fingertip Jacobian, mj_jac),
    clipped to the joint limits. ``data`` must hold the grasp pose (after mj_forward)."""
    size_m, pos_m, rot = box_m
    out = q.copy()
    jacp = np.zeros((3, model.nv))
    for i in range(idx.F):
        c = data.geom_xpos[idx.tip_geom[i]].copy()
        n = _box_direction(c, size_m, pos_m, rot)
        mujoco.mj_jac(model, data, jacp, None, c, int(idx.tip_body[i]))
        Jf = jacp[:, idx.dadr[i]]
        dq = Jf.T @ np.linalg.solve(Jf @ Jf.T + damping**2 * np.eye(3), depth_m * n)
        out[i] = q[i] + dq
    lo = model.actuator_ctrlrange[idx.act.ravel(), 0].reshape(q.shape)
    hi = model.actuator_ctrlrange[idx.act.ravel(), 1].reshape(q.shape)
    return np.clip(out, lo, hi)


# ----------------------------------------------------------------------------- validation


def _simulate(xml: str, q, box_m, config: ValidationConfig) -> ValidationResult:
    """Runs the hold test on a model made by :func:`hand_mjcf` (free object). Needs only
    mujoco and numpy (so it is cheap to run in worker processes)."""
    cfg = config
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    idx = _index(model)
    q = _np(q).reshape(idx.F, idx.J)
    size_m, pos_m, rot = (_np(v) for v in box_m)
    quat0 = _quat(rot)
    oa = idx.obj_qadr

    def pose(hand_q):  # hand at hand_q (and holding it), object at its planned pose, at rest
        mujoco.mj_resetData(model, data)
        _set_hand(model, data, idx, hand_q)
        data.qpos[oa:oa + 3] = pos_m
        data.qpos[oa + 3:oa + 7] = quat0
        data.ctrl[idx.act.ravel()] = hand_q.ravel()
        mujoco.mj_forward(model, data)

    pose(q)  # the planned grasp: penetration and contacts as planned
    ho0, hh0, _ = _contacts(model, data, idx)
    tol_m = cfg.contact_tolerance * INCH
    near0 = _fingers_near(model, data, idx, tol_m)
    box_m = (size_m, pos_m, rot)
    target = squeeze_targets(model, data, idx, q, box_m, cfg.squeeze_depth * INCH)
    pregrasp = squeeze_targets(model, data, idx, q, box_m, -cfg.pregrasp_distance * INCH)

    # DexGraspBench order: start at the pregrasp (fingertips backed off, so a planned soft
    # fingertip penetration does not start the simulation with a rigid overlap), close to
    # the grasp, then squeeze past it; each stage ramps the targets over the waypoints.
    pose(pregrasp)
    for start, end in ((pregrasp, q), (q, target)):
        for k in range(1, cfg.squeeze_waypoints + 1):
            data.ctrl[idx.act.ravel()] = (start + (end - start) * k
                                          / cfg.squeeze_waypoints).ravel()
            mujoco.mj_step(model, data, nstep=cfg.squeeze_substeps)
    mujoco.mj_forward(model, data)
    ho1, _, _ = _contacts(model, data, idx)
    near1 = _fingers_near(model, data, idx, tol_m)
    squeeze_disp = float(np.linalg.norm(data.qpos[oa:oa + 3] - pos_m))
    sig = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, sig))
    mujoco.mj_getState(model, data, state, sig)
    stable = bool(np.all(np.isfinite(state)))

    force = cfg.force_per_mass * cfg.object_mass
    nsteps = int(round(cfg.force_duration / cfg.timestep))
    checks = max(1, min(int(cfg.force_checks), nsteps))
    results = {}
    for name in DIRECTIONS:
        mujoco.mj_setState(model, data, state, sig)
        data.xfrc_applied[:] = 0.0
        data.xfrc_applied[idx.obj_body, :3] = force * np.array(_DIR_VECTORS[name])
        # the worst pose over the checks: DexGraspBench stops at the first failed one, so a
        # direction fails if any check is out of bounds (we go on to report the worst)
        disp = ang = 0.0
        done = 0
        for k in range(1, checks + 1):
            n = (nsteps * k) // checks - done
            done += n
            mujoco.mj_step(model, data, nstep=max(n, 1))
            p, qt = data.qpos[oa:oa + 3], data.qpos[oa + 3:oa + 7]
            ok = bool(np.all(np.isfinite(p)) and np.all(np.isfinite(qt)))
            if not ok:
                disp = ang = math.inf
                break
            disp = max(disp, float(np.linalg.norm(p - pos_m)))
            ang = max(ang, _rotation_angle_deg(qt, quat0))
        stable &= ok
        results[name] = DirectionResult(
            passed=bool(ok and disp < cfg.max_displacement_m and ang < cfg.max_rotation_deg),
            displacement=disp, rotation=ang)
    stable &= not any(w.number for w in data.warning)
    return ValidationResult(
        success=all(r.passed for r in results.values()),
        directions=results,
        max_penetration=ho0 / INCH,
        max_penetration_squeezed=ho1 / INCH,
        hand_hand_penetration=hh0 / INCH,
        fingers_in_contact=int(near1),
        fingers_in_contact_grasp=int(near0),
        squeeze_displacement=squeeze_disp,
        squeeze_targets=target.tolist(),
        stable=stable,
    )


def _job(hand, box, q, config: ValidationConfig):
    """(xml, q, box in metres, config): a picklable job made only of builtins/numpy."""
    size, pos, rot = _box_arrays(box)
    xml = hand_mjcf(hand, box, q=q, free_object=True, config=config)
    return xml, _np(q), (size * INCH, pos * INCH, rot), config


def _run_job(job) -> ValidationResult:
    return _simulate(*job)


def validate_grasp(hand, box, q, config: ValidationConfig | None = None) -> ValidationResult:
    """The hold test (docs/physics.md) for one grasp: ``q`` [F, J] rad, ``box`` in inches
    (hand frame). Returns a :class:`ValidationResult` (``.to_dict()`` for JSON)."""
    return _run_job(_job(hand, box, q, config or ValidationConfig()))


def validate_many(grasps: Sequence[tuple[Any, Any, Any]], processes: int | None = None,
                  config: ValidationConfig | None = None) -> list[ValidationResult]:
    """Hold test for many ``(hand, box, q)`` grasps on a pool of CPU MuJoCo processes
    (``processes`` defaults to the CPU count; 1 runs in this process). Workers are
    started with "spawn" (this process has JAX threads; fork is unsafe)."""
    cfg = config or ValidationConfig()
    jobs = [_job(h, b, q, cfg) for h, b, q in grasps]
    n = processes or os.cpu_count() or 1
    n = max(1, min(n, len(jobs)))
    if n == 1:
        return [_run_job(j) for j in jobs]
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(n) as pool:
        return pool.map(_run_job, jobs, chunksize=max(1, len(jobs) // (4 * n)))
