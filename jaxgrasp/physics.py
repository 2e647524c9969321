"""MuJoCo physics for jaxgrasp: an MJCF model of the hand and the object, and a
DexGraspBench-style hold test in CPU MuJoCo.

Units: jaxgrasp works in inches; MuJoCo works in metres. Everything this module takes or
returns through its public API is in **inches and radians** unless a name says otherwise
(``*_m`` metres, ``*_mm`` millimetres, ``*_deg`` degrees). The conversion happens only when
the model is built (``INCH`` metres per inch, :mod:`jaxgrasp.units`) and when MuJoCo
quantities are read back. The object comes in through its ``geometry()``
(:class:`~jaxgrasp.objects.ObjectGeometry`).

Two ways to a scene:

* The built-in hand (``hand.info.model_path`` is ``None``) with a box: :func:`hand_mjcf`
  writes MJCF text that mirrors the ``Hand`` contract of docs/DESIGN.md exactly: the world
  frame is the hand frame; each finger is a chain of bodies, body ``j`` placed at
  ``joint_offsets[j]`` in body ``j-1`` (the finger base body for ``j = 0``) with no rotation
  of its own, carrying a hinge about ``joint_axes[j]``; so body ``j``'s orientation is
  ``R_{j-1} rot(axis_j, q_j)``, the chain of ``kinematics.forward_kinematics``. Link ``j`` is
  a capsule of its ``link_radius`` from joint ``j`` to joint ``j+1`` (to the fingertip centre
  for the last link); a zero-length link becomes a sphere of that radius; the fingertip is a
  sphere of its ``fingertip_radius``.
* Any other hand or object: :func:`scene_spec` edits the hand's own MJCF (or that text, for
  the built-in hand with another object) with ``mujoco.MjSpec``: free joints removed (the
  hand is fixed in the world), the protocol's options, and the object body (a primitive geom
  of its kind or one mesh geom per convex piece, a free joint, density ``object_mass /
  volume``, the protocol's contact values with a priority above the hand's geoms). The grasp
  is reached through the model's own position actuators (:func:`joint_targets` maps a genome
  onto joint names). See docs/physics.md.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import signal
from collections.abc import Sequence
from typing import Any, NamedTuple

import mujoco
import numpy as np

from jaxgrasp.units import METRES_PER_INCH

__all__ = [
    "INCH",
    "OBJECT_BODY",
    "DIRECTIONS",
    "SQUEEZES",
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
    "validate_async",
    "validation_pool",
    "HandDesc",
    "ModelJob",
    "hand_desc",
    "joint_targets",
    "scene_spec",
    "model_from_hand",
    "posed_data",
    "hand_geoms",
    "root_pose",
]

INCH = METRES_PER_INCH  # metres per inch
OBJECT_BODY = "object"
DIRECTIONS = ("+x", "-x", "+y", "-y", "+z", "-z")
SQUEEZES = ("depth", "balanced")  # ValidationConfig.squeeze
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
    # the constraint solver: MuJoCo's defaults, also for a model file that sets others
    solver_iterations: int = 100
    ls_iterations: int = 50
    solver_tolerance: float = 1e-8
    friction: tuple[float, float] = (0.6, 0.02)   # sliding, torsional (condim 4)
    object_mass: float = 0.1                # kg
    # "stiff hand contacts": solref time constant 2*timestep (the smallest MuJoCo accepts
    # without its safety clamp), damping ratio 1; hard solimp.
    solref: tuple[float, float] = (0.008, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.0001, 0.5, 2.0)
    kp: float = 5.0                         # N m / rad, position actuators (DexGraspBench kp 5)
    # N m / rad: the gain of a model hand's position servos; None keeps the model's own
    model_kp: float | None = None
    joint_damping: float = 0.3              # N m s / rad (treated implicitly by implicitfast)
    armature: float = 0.005                 # kg m^2, keeps kp stable at dt = 4 ms
    pregrasp_distance: float = 0.25         # in, fingertips start this far back from the grasp
    squeeze_depth: float = 0.2              # in, fingertip target travel towards the object
    squeeze_waypoints: int = 10
    squeeze_substeps: int = 10
    # "depth": every fingertip's target squeeze_depth towards the object; "balanced": the
    # fingertips within squeeze_depth press with balanced forces (jaxgrasp.grip) of
    # squeeze_force N normal force in all, inside friction pyramids of squeeze_friction
    # (below the test's friction, for a margin); "depth" where no balanced forces exist
    squeeze: str = "depth"
    squeeze_force: float = 10.0             # N, the balanced squeeze's total normal force
    squeeze_friction: float = 0.5           # the friction the balanced forces may use
    force_per_mass: float = 10.0            # N/kg: force = 10 * m  (1 N for 0.1 kg)
    force_duration: float = 2.0             # s per direction
    # DexGraspBench checks the object pose every 50 steps (0.2 s) while the force acts and
    # fails at the first check out of bounds: a direction passes only if all
    # ``force_checks`` evenly spaced checks are within the limits
    force_checks: int = 10
    max_displacement_m: float = 0.02        # pass if displacement <  2 cm ...
    max_rotation_deg: float = 15.0          # ... and rotation < 15 deg, in every direction
    contact_tolerance: float = 0.02         # in; a finger is "in contact" within this gap

    def __post_init__(self):
        if self.squeeze not in SQUEEZES:
            raise ValueError(f"squeeze must be one of {', '.join(SQUEEZES)}, got "
                             f"{self.squeeze!r}")
        for name in ("squeeze_force", "squeeze_friction"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")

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
    squeeze_kind: str = "depth"       # the squeeze used: "depth" or "balanced"
    stable: bool = True               # False if MuJoCo reported a numerical problem
    max_penetration_body: str | None = None  # the hand body of max_penetration (None: no contact)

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
            "max_penetration_body": self.max_penetration_body,
            "max_penetration_squeezed": float(self.max_penetration_squeezed),
            "hand_hand_penetration": float(self.hand_hand_penetration),
            "fingers_in_contact": int(self.fingers_in_contact),
            "fingers_in_contact_grasp": int(self.fingers_in_contact_grasp),
            "squeeze_displacement": float(self.squeeze_displacement),
            "squeeze_targets": [[float(a) for a in row] for row in self.squeeze_targets],
            "squeeze_kind": self.squeeze_kind,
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
                f"{self.max_penetration:.4f} in ({self.max_penetration * INCH * 1000:.2f} mm"
                f"{', ' + self.max_penetration_body if self.max_penetration_body else ''})")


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
      f'cone="elliptic" impratio="{cfg.impratio}" iterations="{cfg.solver_iterations}" '
      f'ls_iterations="{cfg.ls_iterations}" tolerance="{cfg.solver_tolerance}"/>')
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


def _contacts(model, data, idx: _Index) -> tuple[float, float, set[int], str | None]:
    """(max hand-object penetration m, max hand-hand penetration m, fingers with a contact
    on the object, the hand body of the deepest hand-object contact) from data.contact."""
    hh = 0.0
    fingers: set[int] = set()
    depths = []  # (penetration, hand geom) of each hand-object contact
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        f1, f2 = idx.geom_finger[g1], idx.geom_finger[g2]
        if idx.obj_geom in (g1, g2) and max(f1, f2) >= 0:
            depths.append((-c.dist, g2 if g1 == idx.obj_geom else g1))
            fingers.add(int(max(f1, f2)))
        elif f1 >= 0 and f2 >= 0:
            hh = max(hh, -c.dist)
    ho, body = _deepest(model, depths)
    return ho, hh, fingers, body


def _deepest(model, depths) -> tuple[float, str | None]:
    """``(max(0, deepest penetration), the name of that contact's hand body)`` of
    ``(penetration, hand geom)`` pairs; ``(0.0, None)`` for none."""
    if not depths:
        return 0.0, None
    depth, geom = max(depths)
    body = int(model.geom_bodyid[geom])
    return max(depth, 0.0), mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or \
        f"body {body}"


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


def _force_test(model, data, state: np.ndarray, obj_body: int, oa: int, pos0: np.ndarray,
                quat0: np.ndarray, cfg: ValidationConfig, unit: float = 1.0,
                axes: np.ndarray | None = None) -> tuple[dict[str, DirectionResult], bool]:
    """The six-direction force test from the squeezed ``state`` (mjSTATE_INTEGRATION): per
    direction a force ``force_per_mass * object_mass`` (N) on the object body for
    ``force_duration`` s, checked ``force_checks`` times. ``oa`` is the object's free-joint
    qpos address, ``pos0``/``quat0`` its planned pose (model units), ``unit`` metres per
    model unit, ``axes`` [3, 3] world-from-hand rotation of the directions (default: the
    world's axes). A direction whose simulation diverges (a non-finite pose, or MuJoCo's
    divergence reset, which would put the object back where it started) fails. Returns
    ``({direction: DirectionResult}, every direction stable)``."""
    sig = mujoco.mjtState.mjSTATE_INTEGRATION
    force = cfg.force_per_mass * cfg.object_mass
    nsteps = int(round(cfg.force_duration / cfg.timestep))
    checks = max(1, min(int(cfg.force_checks), nsteps))
    results = {}
    stable = True
    bad = mujoco.mjtWarning.mjWARN_BADQACC
    for name in DIRECTIONS:
        mujoco.mj_resetData(model, data)  # a clean start (after a divergence reset too)
        mujoco.mj_setState(model, data, state, sig)
        resets = data.warning[bad].number  # MuJoCo resets the data when it diverges
        data.xfrc_applied[:] = 0.0
        direction = np.array(_DIR_VECTORS[name])
        data.xfrc_applied[obj_body, :3] = force * (direction if axes is None
                                                   else axes @ direction)
        # the worst pose over the checks: DexGraspBench stops at the first failed one, so a
        # direction fails if any check is out of bounds (we go on to report the worst)
        disp = ang = 0.0
        done = 0
        for k in range(1, checks + 1):
            n = (nsteps * k) // checks - done
            done += n
            mujoco.mj_step(model, data, nstep=max(n, 1))
            p, qt = data.qpos[oa:oa + 3], data.qpos[oa + 3:oa + 7]
            ok = bool(np.all(np.isfinite(p)) and np.all(np.isfinite(qt))
                      and data.warning[bad].number == resets)
            if not ok:
                disp = ang = math.inf
                break
            disp = max(disp, float(np.linalg.norm(p - pos0)) * unit)
            ang = max(ang, _rotation_angle_deg(qt, quat0))
        stable &= ok
        results[name] = DirectionResult(
            passed=bool(ok and disp < cfg.max_displacement_m and ang < cfg.max_rotation_deg),
            displacement=disp, rotation=ang)
    return results, stable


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
    ho0, hh0, _, deepest = _contacts(model, data, idx)
    tol_m = cfg.contact_tolerance * INCH
    near0 = _fingers_near(model, data, idx, tol_m)
    box_m = (size_m, pos_m, rot)
    target, kind = None, "depth"
    if cfg.squeeze == "balanced":
        lo = model.actuator_ctrlrange[idx.act.ravel(), 0].reshape(q.shape)
        hi = model.actuator_ctrlrange[idx.act.ravel(), 1].reshape(q.shape)
        steps = _balanced_steps(
            model, data, [([idx.tip_geom[i]], idx.tip_body[i], [[(int(a), 1.0)]
                                                               for a in idx.dadr[i]])
                          for i in range(idx.F)],
            [cfg.kp * np.eye(idx.J)] * idx.F,
            [(np.maximum(q[i] - lo[i], 0.0), np.maximum(hi[i] - q[i], 0.0))
             for i in range(idx.F)], [idx.obj_geom], idx.obj_body, cfg, INCH, 1.0)
        if steps is not None:
            target, kind = q.copy(), "balanced"
            for f, step in steps.items():
                target[f] += step
            target = np.clip(target, lo, hi)
    if target is None:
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
    ho1, _, _, _ = _contacts(model, data, idx)
    near1 = _fingers_near(model, data, idx, tol_m)
    squeeze_disp = float(np.linalg.norm(data.qpos[oa:oa + 3] - pos_m))
    sig = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, sig))
    mujoco.mj_getState(model, data, state, sig)
    stable = bool(np.all(np.isfinite(state)))

    results, ok = _force_test(model, data, state, idx.obj_body, oa, pos_m, quat0, cfg)
    stable &= ok
    stable &= not any(w.number for w in data.warning)
    return ValidationResult(
        success=stable and all(r.passed for r in results.values()),
        directions=results,
        max_penetration=ho0 / INCH,
        max_penetration_squeezed=ho1 / INCH,
        hand_hand_penetration=hh0 / INCH,
        fingers_in_contact=int(near1),
        fingers_in_contact_grasp=int(near0),
        squeeze_displacement=squeeze_disp,
        squeeze_targets=target.tolist(),
        squeeze_kind=kind,
        stable=stable,
        max_penetration_body=deepest,
    )




# ----------------------------------------------------------------------------- any hand, any object
#
# A hand read from a model (``hand.info.model_path``) and any object kind go through a scene
# built with ``mujoco.MjSpec``: the user's own MJCF (or, for the built-in hand with an object
# that is not a box, :func:`hand_mjcf`'s text), the protocol's options, and the object body.
# The grasp is reached through the model's own actuators. The built-in hand with a box keeps
# the MJCF text path above (its numbers are the reference of tests/test_physics.py).

#: MuJoCo geom type of each primitive ``ObjectGeometry.kind``.
_PRIMITIVES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
}
_FAR = 10.0  # model units: distmax of the fingertip-object distance queries


class HandDesc(NamedTuple):
    """How a genome maps onto an MJCF model (builtins only: picklable, cheap to send).

    Attributes:
        source: ``("file", path)`` of the user's MJCF or ``("xml", text)``.
        root_body: the body whose frame is the hand frame (``None``: the world).
        joint_names: ``[F][J]`` MJCF joint per genome entry (``None``: padding).
        fingertip_names: ``[F]`` fingertip geom, site or body names.
        couplings: ``(finger, joint, source, scale, offset)`` tuples.
        fixed_joints: ``(name, angle)`` of the hinge joints held and not searched.
        model_unit: metres per model length unit.
    """

    source: tuple[str, str]
    root_body: str | None
    joint_names: tuple[tuple[str | None, ...], ...]
    fingertip_names: tuple[str, ...]
    couplings: tuple[tuple[int, int, int, float, float], ...] = ()
    fixed_joints: tuple[tuple[str, float], ...] = ()
    model_unit: float = 1.0


def hand_desc(hand, config: ValidationConfig | None = None) -> HandDesc:
    """:class:`HandDesc` of ``hand``: its own model when ``hand.info.model_path`` is set,
    else the built-in chain of :func:`hand_mjcf` (joints ``f{i}_j{j}``, tips ``f{i}_tip``)."""
    info = hand.info
    if info.model_path:
        return HandDesc(
            source=("file", str(info.model_path)), root_body=info.root_body,
            joint_names=tuple(tuple(r) for r in info.joint_names),
            fingertip_names=tuple(info.fingertip_names),
            couplings=tuple((c.finger, c.joint, c.source, float(c.scale), float(c.offset))
                            for c in info.couplings),
            fixed_joints=tuple((n, float(a)) for n, a in info.fixed_joints),
            model_unit=float(info.model_unit))
    F, J = np.shape(hand.lower)
    return HandDesc(source=("xml", hand_mjcf(hand, None, config=config)), root_body="hand",
                    joint_names=tuple(tuple(f"f{i}_j{j}" for j in range(J)) for i in range(F)),
                    fingertip_names=tuple(f"f{i}_tip" for i in range(F)))


def _joint_map(desc_or_info, q) -> dict[str, float]:
    """``{joint name: angle}`` of genome ``q`` [F, J] under ``joint_names``, ``couplings``
    and ``fixed_joints`` of a :class:`HandDesc` or ``HandInfo``."""
    q = _np(q).reshape(len(desc_or_info.joint_names), -1)
    out = {n: float(a) for n, a in desc_or_info.fixed_joints}
    for f, row in enumerate(desc_or_info.joint_names):
        for j, name in enumerate(row):
            if name is not None:
                out[name] = float(q[f, j])
    for c in desc_or_info.couplings:
        f, j, s, scale, offset = (c if isinstance(c, tuple) else
                                  (c.finger, c.joint, c.source, c.scale, c.offset))
        name = desc_or_info.joint_names[f][j]
        if name is not None:
            out[name] = float(offset + scale * q[f, s])
    return out


def joint_targets(hand, q) -> dict[str, float]:
    """``{MJCF joint name: angle}`` (rad) of genome ``q`` [F, J] from ``hand.info``: every
    named joint takes its entry, a coupled joint ``offset + scale * q[f, source]``, the
    fixed joints their angle. Padding entries (name ``None``) are left out."""
    return _joint_map(hand.info, q)


def _object_record(geometry, scale: float) -> dict[str, Any]:
    """An :class:`~jaxgrasp.objects.ObjectGeometry` as builtins/numpy in model units
    (``scale`` model units per inch): kind, dims, pose (hand frame), pieces in the object
    frame, volume."""
    pos = _np(geometry.position).reshape(3)
    rot = _np(geometry.rotation).reshape(3, 3)
    return {
        "kind": geometry.kind,
        # a primitive's lengths (a mesh is its pieces: its dims are not lengths)
        "dims": ({} if geometry.kind == "mesh" else
                 {k: _np(v) * scale for k, v in dict(geometry.dims).items()}),
        "position": pos * scale, "rotation": rot,
        "pieces": [((_np(p).reshape(-1, 3) - pos) @ rot) * scale for p in geometry.pieces],
        "volume": None if geometry.volume is None else float(geometry.volume) * scale**3,
    }


def _primitive_size(kind: str, dims: dict) -> np.ndarray:
    """MuJoCo ``size`` of a primitive from ``ObjectGeometry.dims`` (same length unit)."""
    if kind == "box":
        return _np(dims["size"]).reshape(3) / 2
    if kind == "sphere":
        return np.array([float(dims["radius"]), 0.0, 0.0])
    if kind in ("cylinder", "capsule"):
        return np.array([float(dims["radius"]), float(dims["height"]) / 2, 0.0])
    if kind == "ellipsoid":
        return _np(dims["radii"]).reshape(3)
    raise ValueError(f"unknown object kind {kind!r}; known: {sorted(_PRIMITIVES)} and 'mesh'")


def _volume(rec: dict) -> float:
    """The object's volume (model units^3): ``rec["volume"]`` when given, else from the
    primitive's dims or the convex hulls of the pieces."""
    if rec["volume"]:
        return float(rec["volume"])
    kind, s = rec["kind"], None if rec["kind"] == "mesh" else _primitive_size(rec["kind"],
                                                                               rec["dims"])
    if kind == "box":
        return float(8 * np.prod(s))
    if kind == "sphere":
        return 4 / 3 * math.pi * s[0] ** 3
    if kind == "cylinder":
        return math.pi * s[0] ** 2 * 2 * s[1]
    if kind == "capsule":
        return math.pi * s[0] ** 2 * 2 * s[1] + 4 / 3 * math.pi * s[0] ** 3
    if kind == "ellipsoid":
        return 4 / 3 * math.pi * float(np.prod(s))
    from scipy.spatial import ConvexHull

    return float(sum(ConvexHull(p).volume for p in rec["pieces"]))


def _add_object(spec: mujoco.MjSpec, rec: dict, pos: np.ndarray, quat: np.ndarray,
                cfg: ValidationConfig, free: bool, contype: int, priority: int) -> None:
    """Adds body ``object`` at world pose ``(pos, quat)``: a primitive geom of its kind or
    one mesh geom per convex piece (assets ``object_piece{k}`` from the vertex arrays), a
    free joint ``object_free`` (if ``free``); density = ``object_mass / volume``; contact
    values of the protocol with ``priority`` above the hand's, so they are the contacts'."""
    body = spec.worldbody.add_body(name=OBJECT_BODY, pos=pos, quat=quat)
    if free:
        body.add_freejoint(name="object_free")
    density = cfg.object_mass / _volume(rec)
    sl, st = cfg.friction
    common = dict(density=density, condim=4, friction=[sl, st, 0.0001],
                  solref=list(cfg.solref), solimp=list(cfg.solimp), contype=contype,
                  conaffinity=contype, priority=priority)
    if rec["kind"] == "mesh":
        if not rec["pieces"]:
            raise ValueError("a mesh object needs convex pieces (ObjectGeometry.pieces)")
        for k, piece in enumerate(rec["pieces"]):
            spec.add_mesh(name=f"object_piece{k}", uservert=piece.ravel().tolist())
            body.add_geom(name=f"{OBJECT_BODY}_{k}", type=mujoco.mjtGeom.mjGEOM_MESH,
                          meshname=f"object_piece{k}", **common)
    else:
        body.add_geom(name=OBJECT_BODY, type=_PRIMITIVES[rec["kind"]],
                      size=_primitive_size(rec["kind"], rec["dims"]), **common)


def _spec(desc: HandDesc) -> mujoco.MjSpec:
    kind, value = desc.source
    return mujoco.MjSpec.from_file(value) if kind == "file" else mujoco.MjSpec.from_string(value)


def _set_servo_gain(spec: mujoco.MjSpec, kp: float) -> None:
    """Every position servo of ``spec`` (force ``kp_a (ctrl - length)``: a gain ``kp_a > 0``
    with the bias ``-kp_a`` on the length) gets the gain ``kp``; other actuators stay."""
    for act in spec.actuators:
        gain, bias = act.gainprm[0], act.biasprm[1]
        if gain > 0.0 and bias == -gain:
            act.gainprm[0], act.biasprm[1] = kp, -kp


def _fix_root(spec: mujoco.MjSpec, root_body: str | None) -> None:
    """Deletes the free joints of ``root_body`` and of the bodies above it (every free joint
    when ``root_body`` is ``None``): the hand is fixed in the world."""
    chain = None
    if root_body is not None:
        body = spec.body(root_body)
        if body is None:
            raise ValueError(f"root body {root_body!r} not in the model")
        chain = set()
        while body is not None and body.name != "world":
            chain.add(body.name)
            body = body.parent
    for joint in list(spec.joints):
        if joint.type == mujoco.mjtJoint.mjJNT_FREE and (
                chain is None or joint.parent.name in chain):
            spec.delete(joint)


def _set_joints(model, data, angles: dict[str, float]) -> None:
    for name, a in angles.items():
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ValueError(f"joint {name!r} not in the model")
        data.qpos[model.jnt_qposadr[jid]] = a


def _root_pose(model, data, root_body: str | None) -> tuple[np.ndarray, np.ndarray]:
    """World (position, rotation [3, 3]) of ``root_body`` in ``data`` (after kinematics)."""
    if root_body is None:
        return np.zeros(3), np.eye(3)
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root_body)
    if bid < 0:
        raise ValueError(f"root body {root_body!r} not in the model")
    return data.xpos[bid].copy(), data.xmat[bid].reshape(3, 3).copy()


def scene_spec(desc: HandDesc, obj_rec: dict | None = None, angles: dict | None = None, *,
               free_object: bool = True, config: ValidationConfig | None = None
               ) -> mujoco.MjSpec:
    """The hold test's scene as an ``MjSpec``: the hand's model with the free joints at and
    above its root body removed, the protocol's options (timestep, no gravity, implicitfast,
    elliptic cone, impratio, the solver's iterations and tolerance) and, with ``obj_rec``
    (:func:`_object_record`), the object placed at the hand root body's world pose (joints
    at ``angles``, others at ``qpos0``) composed with its pose in the hand frame."""
    cfg = config or ValidationConfig()
    spec = _spec(desc)
    _fix_root(spec, desc.root_body)
    if cfg.model_kp is not None:
        _set_servo_gain(spec, cfg.model_kp)
    spec.option.timestep = cfg.timestep
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = cfg.impratio
    # MuJoCo's own solver defaults, whatever the model file sets (a model tuned for MJX may
    # ask for a single solver iteration, which leaves stiff contacts unresolved)
    spec.option.iterations = cfg.solver_iterations
    spec.option.ls_iterations = cfg.ls_iterations
    spec.option.tolerance = cfg.solver_tolerance
    if obj_rec is None:
        return spec
    model = spec.compile()
    data = mujoco.MjData(model)
    _set_joints(model, data, angles or {})
    mujoco.mj_kinematics(model, data)
    t, r = _root_pose(model, data, desc.root_body)
    hand_geoms = [g for g in range(model.ngeom)
                  if model.geom_contype[g] or model.geom_conaffinity[g]]
    bits = 0
    for g in hand_geoms:
        bits |= int(model.geom_contype[g]) | int(model.geom_conaffinity[g])
    priority = 1 + max([int(model.geom_priority[g]) for g in hand_geoms], default=0)
    _add_object(spec, obj_rec, t + r @ obj_rec["position"], _quat(r @ obj_rec["rotation"]),
                cfg, free_object, bits or 1, priority)
    return spec


class _Finger(NamedTuple):
    independent: list[int]       # genome entries searched (named, not coupled)
    dofs: list[list[tuple[int, float]]]  # per independent entry: (dof, weight) of the
    #                                      joints it moves (itself 1, coupled joints scale)
    tip_geoms: list[int]         # collision geoms of the fingertip
    tip_body: int


class _Scene(NamedTuple):
    """Look-ups into a scene made by :func:`scene_spec` (from names, never assumed)."""

    fingers: list[_Finger]
    geom_finger: np.ndarray      # [ngeom] finger of each geom, -1 palm / object
    hand_geoms: list[int]        # collision geoms of the hand
    obj_geoms: list[int]
    obj_body: int
    obj_qadr: int                # -1 if the object has no free joint
    actuators: list[tuple[int, list[tuple[str, float]]]]  # (id, [(joint, coef)])
    ranges: dict[str, tuple[float, float]]  # limited joints' ranges


def _id(model, kind, name: str) -> int:
    return mujoco.mj_name2id(model, kind, name)


def _subtree(model, body: int, rigid: bool = False) -> set[int]:
    """``body`` and its descendants; ``rigid``: only those reached without passing a joint
    (welded to it)."""
    out = {body}
    for b in range(body + 1, model.nbody):  # bodies are numbered parents first
        if model.body_parentid[b] in out and not (rigid and model.body_jntnum[b]):
            out.add(b)
    return out


def _tip_geoms(model, name: str, collide: set[int]) -> tuple[list[int], int]:
    """(collision geoms, body) of a fingertip named as a geom, a site or a body; a site's or
    body's geoms are those of its body's rigid part (:func:`_subtree`), where
    :func:`jaxgrasp.mjcf.from_mjcf` finds the fingertip."""
    g = _id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    if g >= 0:
        return [g], int(model.geom_bodyid[g])
    s = _id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    b = int(model.site_bodyid[s]) if s >= 0 else _id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if b < 0:
        raise ValueError(f"fingertip {name!r} is no geom, site or body of the model")
    part = _subtree(model, b, rigid=True)
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] in part and g in collide]
    if not geoms:
        raise ValueError(f"fingertip {name!r}: its body has no collision geom")
    return geoms, b


def _scene_index(model, desc: HandDesc) -> _Scene:
    obj_body = _id(model, mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY)
    obj_geoms = [g for g in range(model.ngeom) if obj_body >= 0 and model.geom_bodyid[g]
                 == obj_body]
    hand_geoms = [g for g in range(model.ngeom) if g not in obj_geoms
                  and (model.geom_contype[g] or model.geom_conaffinity[g])]
    collide = set(hand_geoms)
    jid = lambda n: _id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
    coupled = {(c[0], c[1]): c for c in desc.couplings}
    gf = -np.ones(model.ngeom, dtype=int)
    fingers = []
    for f, row in enumerate(desc.joint_names):
        bodies: set[int] = set()
        independent, dofs = [], []
        for j, name in enumerate(row):
            if name is None:
                continue
            if jid(name) < 0:
                raise ValueError(f"joint {name!r} not in the model")
            bodies |= _subtree(model, int(model.jnt_bodyid[jid(name)]))
            if (f, j) in coupled:
                continue
            cols = [(int(model.jnt_dofadr[jid(name)]), 1.0)]
            for c in desc.couplings:
                if c[0] == f and c[2] == j and row[c[1]] is not None:
                    cols.append((int(model.jnt_dofadr[jid(row[c[1]])]), float(c[3])))
            independent.append(j)
            dofs.append(cols)
        for g in hand_geoms:
            if gf[g] < 0 and model.geom_bodyid[g] in bodies:
                gf[g] = f
        tips, tip_body = _tip_geoms(model, desc.fingertip_names[f], collide)
        fingers.append(_Finger(independent, dofs, tips, tip_body))
    actuators = []
    for a in range(model.nu):
        kind, target = model.actuator_trntype[a], int(model.actuator_trnid[a, 0])
        if kind == mujoco.mjtTrn.mjTRN_JOINT:
            actuators.append((a, [(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT,
                                                     target), 1.0)]))
        elif kind == mujoco.mjtTrn.mjTRN_TENDON:
            adr, num = model.tendon_adr[target], model.tendon_num[target]
            terms = [(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT,
                                        int(model.wrap_objid[w])), float(model.wrap_prm[w]))
                     for w in range(adr, adr + num)
                     if model.wrap_type[w] == mujoco.mjtWrap.mjWRAP_JOINT]
            actuators.append((a, terms))
    ranges = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j):
              (float(model.jnt_range[j, 0]), float(model.jnt_range[j, 1]))
              for j in range(model.njnt) if model.jnt_limited[j]}
    fj = _id(model, mujoco.mjtObj.mjOBJ_JOINT, "object_free")
    return _Scene(fingers, gf, hand_geoms, obj_geoms, obj_body,
                  int(model.jnt_qposadr[fj]) if fj >= 0 else -1, actuators, ranges)


def _ctrl(model, sc: _Scene, angles: dict[str, float]) -> np.ndarray:
    """Actuator targets ``[nu]`` of the joint angles: a joint actuator its joint's angle, a
    tendon actuator ``sum coef * q`` (joints not in ``angles`` at ``qpos0``), clipped to
    ``ctrlrange``."""
    ctrl = np.zeros(model.nu)
    for a, terms in sc.actuators:
        v = 0.0
        for name, coef in terms:
            if name in angles:
                q = angles[name]
            else:
                q = model.qpos0[model.jnt_qposadr[_id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]]
            v += coef * q
        ctrl[a] = v
    lim = model.actuator_ctrllimited.astype(bool)
    ctrl[lim] = np.clip(ctrl[lim], model.actuator_ctrlrange[lim, 0],
                        model.actuator_ctrlrange[lim, 1])
    return ctrl


def _nearest(model, data, geoms1, geoms2, distmax: float = _FAR
             ) -> tuple[float, np.ndarray, int]:
    """(signed distance, fromto [6], geom of ``geoms1``) of the closest pair."""
    best = (math.inf, np.zeros(6), -1)
    ft = np.zeros(6)
    for g1 in geoms1:
        for g2 in geoms2:
            d = mujoco.mj_geomDistance(model, data, int(g1), int(g2), distmax, ft)
            if d < best[0]:
                best = (d, ft.copy(), int(g1))
    return best


def _finger_step(model, data, sc: _Scene, f: int, row: np.ndarray, depth: float,
                 damping: float = 1e-3) -> np.ndarray:
    """Genome row ``row`` [J] of finger ``f`` after a damped-least-squares step moving its
    fingertip's nearest point ``depth`` (model units) towards the object's nearest point
    (mj_geomDistance), over the finger's independent joints (a coupled joint adds
    ``scale *`` its Jacobian column to its source's). ``data`` holds the pose (kinematics)."""
    fg = sc.fingers[f]
    d, ft, g = _nearest(model, data, fg.tip_geoms, sc.obj_geoms)
    point = ft[:3].copy()
    v = (ft[3:] - ft[:3]) * (1.0 if d >= 0 else -1.0)
    if g < 0 or not np.isfinite(d) or np.linalg.norm(v) < 1e-12:  # touching or far: centre
        point = data.geom_xpos[fg.tip_geoms[0]].copy()
        v = data.xipos[sc.obj_body] - point
    n = v / max(np.linalg.norm(v), 1e-12)
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jac(model, data, jacp, None, point, int(fg.tip_body))
    out = row.copy()
    if not fg.independent:
        return out
    Jf = np.stack([sum(w * jacp[:, dof] for dof, w in cols) for cols in fg.dofs], axis=1)
    dq = Jf.T @ np.linalg.solve(Jf @ Jf.T + damping**2 * np.eye(3), depth * n)
    out[fg.independent] += dq
    return out


def _clip_genome(desc: HandDesc, sc: _Scene, q: np.ndarray) -> np.ndarray:
    """``q`` with every named, independent entry clipped to its joint's range."""
    out = q.copy()
    for f, row in enumerate(desc.joint_names):
        for j in sc.fingers[f].independent:
            lo, hi = sc.ranges.get(row[j], (-math.inf, math.inf))
            out[f, j] = min(max(out[f, j], lo), hi)
    return out


def _model_contacts(model, data, sc: _Scene) -> tuple[float, float, set[int], str | None]:
    """(max hand-object penetration, max penetration between different fingers, fingers
    touching the object, the hand body of the deepest hand-object contact), model units,
    from data.contact."""
    hh = 0.0
    fingers: set[int] = set()
    depths = []  # (penetration, hand geom) of each hand-object contact
    obj = set(sc.obj_geoms)
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        f1, f2 = sc.geom_finger[g1], sc.geom_finger[g2]
        if (g1 in obj) != (g2 in obj):
            depths.append((-c.dist, g2 if g1 in obj else g1))
            if max(f1, f2) >= 0:
                fingers.add(int(max(f1, f2)))
        elif f1 >= 0 and f2 >= 0 and f1 != f2:
            hh = max(hh, -c.dist)
    ho, body = _deepest(model, depths)
    return ho, hh, fingers, body


def _model_fingers_near(model, data, sc: _Scene, tol: float) -> int:
    n = 0
    for f in range(len(sc.fingers)):
        geoms = [g for g in sc.hand_geoms if sc.geom_finger[g] == f]
        n += bool(geoms) and _nearest(model, data, geoms, sc.obj_geoms, tol + 0.01)[0] <= tol
    return n


def hand_geoms(model: mujoco.MjModel, hand) -> list[tuple[int, int]]:
    """``(geom id, finger)`` of every collision geom of the hand in ``model`` (a scene of
    :func:`model_from_hand`): finger ``i`` when the geom's body is on finger ``i``'s chain
    (the bodies of its joints and their descendants), ``-1`` for the palm and the rest."""
    sc = _scene_index(model, hand_desc(hand))
    return [(g, int(sc.geom_finger[g])) for g in sc.hand_geoms]


def root_pose(model: mujoco.MjModel, data: mujoco.MjData, hand
              ) -> tuple[np.ndarray, np.ndarray]:
    """World ``(position [3], rotation [3, 3])`` of the hand's root body in ``data`` (model
    units): the hand frame of its arrays."""
    return _root_pose(model, data, hand_desc(hand).root_body)


class ModelJob(NamedTuple):
    """A picklable hold-test job for any hand and object (no JAX arrays)."""

    desc: HandDesc
    q: np.ndarray        # [F, J] genome, rad
    obj: dict            # _object_record, model units
    config: ValidationConfig


def model_from_hand(hand, obj=None, q=None, *, free_object: bool = True,
                    config: ValidationConfig | None = None) -> mujoco.MjModel:
    """Compiled hold-test scene of ``hand`` (its own MJCF when ``hand.info.model_path`` is
    set) and, if given, ``obj`` (anything with ``geometry()``), placed as planned for the
    joint angles ``q`` [F, J] (rad; they matter only through the joints above the root)."""
    desc = hand_desc(hand, config)
    F, J = len(desc.joint_names), max((len(r) for r in desc.joint_names), default=0)
    q0 = np.zeros((F, J)) if q is None else _np(q).reshape(F, J)
    rec = None if obj is None else _object_record(obj.geometry(), INCH / desc.model_unit)
    return scene_spec(desc, rec, _joint_map(desc, q0), free_object=free_object,
                      config=config).compile()


def posed_data(model: mujoco.MjModel, hand, q) -> mujoco.MjData:
    """``MjData`` of ``model`` (:func:`model_from_hand`) with the hand's joints at genome
    ``q`` [F, J] (:func:`joint_targets`), the actuators' targets set, after mj_forward."""
    desc = hand_desc(hand)
    data = mujoco.MjData(model)
    angles = _joint_map(desc, q)
    _set_joints(model, data, angles)
    data.ctrl[:] = _ctrl(model, _scene_index(model, desc), angles)
    mujoco.mj_forward(model, data)
    return data


def _simulate_model(job: ModelJob) -> ValidationResult:
    """The hold test on a scene of :func:`scene_spec` (any hand, any object)."""
    desc, cfg = job.desc, job.config
    unit = desc.model_unit
    per_inch = INCH / unit  # model units per inch
    q = _np(job.q).reshape(len(desc.joint_names), -1)
    model = scene_spec(desc, job.obj, _joint_map(desc, q), config=cfg).compile()
    data = mujoco.MjData(model)
    sc = _scene_index(model, desc)
    oa = sc.obj_qadr
    pos0 = model.qpos0[oa:oa + 3].copy()
    quat0 = model.qpos0[oa + 3:oa + 7].copy()

    def pose(genome):  # hand at genome (and holding it), object at its planned pose
        mujoco.mj_resetData(model, data)
        angles = _joint_map(desc, genome)
        _set_joints(model, data, angles)
        data.ctrl[:] = _ctrl(model, sc, angles)
        mujoco.mj_forward(model, data)

    def stepped(depth):
        return _clip_genome(desc, sc, np.stack(
            [_finger_step(model, data, sc, f, q[f], depth) for f in range(len(sc.fingers))]))

    pose(q)
    axes = _root_pose(model, data, desc.root_body)[1]  # the forces act along the hand's axes
    ho0, hh0, _, deepest = _model_contacts(model, data, sc)
    tol = cfg.contact_tolerance * per_inch
    near0 = _model_fingers_near(model, data, sc, tol)
    target, kind = None, "depth"
    if cfg.squeeze == "balanced":
        steps = _balanced_steps(
            model, data, [(fg.tip_geoms, fg.tip_body, fg.dofs) for fg in sc.fingers],
            [_finger_stiffness(model, sc, f) for f in range(len(sc.fingers))],
            [_room(desc, sc, q, f) for f in range(len(sc.fingers))], sc.obj_geoms,
            sc.obj_body, cfg, per_inch, unit)
        if steps is not None:
            target, kind = q.copy(), "balanced"
            for f, step in steps.items():
                target[f, sc.fingers[f].independent] += step
            target = _clip_genome(desc, sc, target)
    if target is None:
        target = stepped(cfg.squeeze_depth * per_inch)
    pregrasp = stepped(-cfg.pregrasp_distance * per_inch)

    pose(pregrasp)
    for start, end in ((pregrasp, q), (q, target)):
        for k in range(1, cfg.squeeze_waypoints + 1):
            g = start + (end - start) * k / cfg.squeeze_waypoints
            data.ctrl[:] = _ctrl(model, sc, _joint_map(desc, g))
            mujoco.mj_step(model, data, nstep=cfg.squeeze_substeps)
    mujoco.mj_forward(model, data)
    ho1, _, _, _ = _model_contacts(model, data, sc)
    near1 = _model_fingers_near(model, data, sc, tol)
    squeeze_disp = float(np.linalg.norm(data.qpos[oa:oa + 3] - pos0)) * unit
    sig = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, sig))
    mujoco.mj_getState(model, data, state, sig)
    stable = bool(np.all(np.isfinite(state)))
    results, ok = _force_test(model, data, state, sc.obj_body, oa, pos0, quat0, cfg, unit,
                              axes)
    stable &= ok and not any(w.number for w in data.warning)
    return ValidationResult(
        success=stable and all(r.passed for r in results.values()),
        directions=results,
        max_penetration=ho0 / per_inch,
        max_penetration_squeezed=ho1 / per_inch,
        hand_hand_penetration=hh0 / per_inch,
        fingers_in_contact=int(near1),
        fingers_in_contact_grasp=int(near0),
        squeeze_displacement=squeeze_disp,
        squeeze_targets=target.tolist(),
        squeeze_kind=kind,
        stable=stable,
        max_penetration_body=deepest,
    )


def _room(desc: HandDesc, sc: _Scene, q: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray]:
    """How far finger ``f``'s independent entries of ``q`` may move down and up within
    their joints' ranges (``inf`` for an unlimited joint)."""
    names = [desc.joint_names[f][j] for j in sc.fingers[f].independent]
    lo = np.array([sc.ranges.get(n, (-math.inf, math.inf))[0] for n in names])
    hi = np.array([sc.ranges.get(n, (-math.inf, math.inf))[1] for n in names])
    row = q[f, sc.fingers[f].independent]
    return np.maximum(row - lo, 0.0), np.maximum(hi - row, 0.0)


def _finger_stiffness(model, sc: _Scene, f: int) -> np.ndarray:
    """``[k, k]`` servo stiffness (torque per rad) of finger ``f``'s independent genome
    entries: ``Mᵀ diag(kp) M``, ``M`` the actuators' length change per entry (a joint
    actuator 1, a fixed tendon its coefficient, a coupled joint its scale)."""
    fg = sc.fingers[f]
    dof_of = lambda name: int(model.jnt_dofadr[_id(model, mujoco.mjtObj.mjOBJ_JOINT, name)])
    weights = [dict(cols) for cols in fg.dofs]
    rows, kp = [], []
    for a, terms in sc.actuators:
        row = [sum(coef * w.get(dof_of(name), 0.0) for name, coef in terms) for w in weights]
        if any(row) and model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_AFFINE:
            rows.append(row)
            kp.append(-float(model.actuator_biasprm[a, 1]))
    if not rows:
        return np.zeros((len(weights), len(weights)))
    m = np.asarray(rows)
    return m.T @ (np.asarray(kp)[:, None] * m)


def _balanced_steps(model, data, tips: list[tuple[list[int], int, list[list[tuple[int, float]]]]],
                    stiffness: list[np.ndarray], room: list[tuple[np.ndarray, np.ndarray]],
                    obj_geoms: list[int], obj_body: int, cfg: ValidationConfig,
                    per_inch: float, unit: float) -> dict[int, np.ndarray] | None:
    """The balanced squeeze (:mod:`jaxgrasp.grip`) as ``{finger: target step of its servoed
    entries}``: the fingertips within ``squeeze_depth`` of the object press it with balanced
    forces of ``squeeze_force`` N in all (friction pyramids of ``squeeze_friction``); the
    others keep their grasp angles. ``tips`` [F]: (fingertip geoms, body, per servoed entry
    its ``(dof, weight)`` columns); ``stiffness`` [F] their ``[k, k]`` servo stiffness.
    ``room`` [F]: how far each servoed entry may move down and up (>= 0, its joint range);
    the forces are scaled down together, so that they stay balanced, where a step would leave
    it. ``None`` when fewer than two fingertips touch or no balanced forces exist. ``data``
    holds the grasp pose."""
    from jaxgrasp.grip import balanced_forces, servo_step

    reach = cfg.squeeze_depth * per_inch
    points, normals, rows = [], [], []
    for f, (geoms, body, dofs) in enumerate(tips):
        if not dofs:
            continue
        d, ft, g = _nearest(model, data, geoms, obj_geoms)
        v = (ft[3:] - ft[:3]) * (1.0 if d >= 0 else -1.0)
        if g < 0 or not np.isfinite(d) or d > reach or np.linalg.norm(v) < 1e-12:
            continue
        point = (ft[:3] + ft[3:]) / 2
        jacp = np.zeros((3, model.nv))
        mujoco.mj_jac(model, data, jacp, None, point, int(body))
        jac = np.stack([sum(w * jacp[:, dof] for dof, w in cols) for cols in dofs], axis=1)
        points.append(point)
        normals.append(v / np.linalg.norm(v))
        rows.append((f, jac))
    if len(points) < 2:
        return None
    forces = balanced_forces(np.array(points), np.array(normals), data.xipos[obj_body],
                             cfg.squeeze_friction, cfg.squeeze_force / unit)
    if forces is None:
        return None
    steps = {f: servo_step(jac, stiffness[f], force)
             for (f, jac), force in zip(rows, forces, strict=True)}
    fit = 1.0
    for f, step in steps.items():
        down, up = room[f]
        need = np.where(step < 0, -step / np.maximum(down, 1e-12), step / np.maximum(up, 1e-12))
        fit = min(fit, 1.0 / max(float(np.max(need, initial=0.0)), 1e-12))
    return {f: fit * step for f, step in steps.items()}


def _job(hand, obj, q, config: ValidationConfig):
    """A picklable job made only of builtins/numpy: ``(xml, q, box in metres, config)`` for
    the built-in hand with a box (the MJCF text path), else a :class:`ModelJob`."""
    geometry = obj.geometry()
    if not hand.info.model_path and geometry.kind == "box":
        size, pos, rot = _box_arrays(obj)
        xml = hand_mjcf(hand, obj, q=q, free_object=True, config=config)
        return xml, _np(q), (size * INCH, pos * INCH, rot), config
    desc = hand_desc(hand, config)
    return ModelJob(desc, _np(q), _object_record(geometry, INCH / desc.model_unit), config)


def _run_job(job) -> ValidationResult:
    return _simulate_model(job) if isinstance(job, ModelJob) else _simulate(*job)


def validate_grasp(hand, obj, q, config: ValidationConfig | None = None) -> ValidationResult:
    """The hold test (docs/physics.md) for one grasp: ``q`` [F, J] rad (the genome), ``obj``
    anything with ``geometry()`` (inches, hand frame). A hand with ``info.model_path`` is
    simulated in its own MJCF through its own actuators. Returns a
    :class:`ValidationResult` (``.to_dict()`` for JSON)."""
    return _run_job(_job(hand, obj, q, config or ValidationConfig()))


def validation_pool(processes: int | None = None):
    """A pool of ``processes`` (default: the CPU count) MuJoCo worker processes for
    :func:`validate_many`'s ``pool``, started with "spawn" (this process has JAX threads; fork
    is unsafe).  Start one and pass it to every call of a long run: a worker imports
    jaxgrasp (and so jax) when it starts, which takes seconds.  The workers ignore Ctrl-C
    (the caller's process handles it); use it as a context manager, which ends them."""
    n = max(1, processes or os.cpu_count() or 1)
    return multiprocessing.get_context("spawn").Pool(
        n, initializer=signal.signal, initargs=(signal.SIGINT, signal.SIG_IGN))


def validate_async(grasps: Sequence[tuple[Any, Any, Any]], pool,
                   config: ValidationConfig | None = None):
    """:func:`validate_many` on ``pool`` (:func:`validation_pool`) without waiting: the
    jobs are made here and handed to the pool's processes, and the returned handle's
    ``get()`` gives the list of :class:`ValidationResult` (in order) when they are done, so
    that the caller can go on (e.g. search the next object on the device) meanwhile."""
    cfg = config or ValidationConfig()
    return pool.map_async(_run_job, [_job(h, b, q, cfg) for h, b, q in grasps])


def validate_many(grasps: Sequence[tuple[Any, Any, Any]], processes: int | None = None,
                  config: ValidationConfig | None = None, pool=None) -> list[ValidationResult]:
    """Hold test for many ``(hand, object, q)`` grasps on CPU MuJoCo processes: on ``pool``
    (:func:`validation_pool`, kept across calls) when given, else on a pool of ``processes``
    started for this call (default: the CPU count; 1 runs in this process)."""
    cfg = config or ValidationConfig()
    jobs = [_job(h, b, q, cfg) for h, b, q in grasps]
    if pool is not None:
        return pool.map(_run_job, jobs) if jobs else []
    n = processes or os.cpu_count() or 1
    n = max(1, min(n, len(jobs)))
    if n == 1:
        return [_run_job(j) for j in jobs]
    with validation_pool(n) as pool:
        return pool.map(_run_job, jobs, chunksize=max(1, len(jobs) // (4 * n)))
