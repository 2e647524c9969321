"""MuJoCo physics for hands read from a model and for every object kind.

The hands engineer's ``jaxgrasp.mjcf`` and the objects engineer's shapes and meshes are stood
in for here: a ``HandInfo`` (and a matching ``Hand``) is read from the model with mujoco (each
finger the chain of hinge joints from the palm to a leaf body), and an object is anything whose
``geometry()`` returns an :class:`~jaxgrasp.objects.ObjectGeometry`.
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
trimesh = pytest.importorskip("trimesh")

from jaxgrasp import physics as P  # noqa: E402
from jaxgrasp.hands import Coupling, Finger, HandInfo, hand_from_fingers, salisbury_hand  # noqa: E402
from jaxgrasp.objects import ObjectGeometry  # noqa: E402

SHARED = Path(os.environ.get("JAXGRASP_SHARED", "/work/shared"))
ALLEGRO = SHARED / "hands" / "allegro_right" / "right_hand.xml"
RANDOM_OBJ = SHARED / "objects" / "random"
needs_allegro = pytest.mark.skipif(not ALLEGRO.exists(), reason=f"needs {ALLEGRO}")
IN = P.INCH


def _shadow_path() -> Path:
    try:
        import mujoco.mjx as mjx
    except Exception:  # pragma: no cover - mjx missing
        return Path("/nonexistent")
    return Path(os.path.dirname(mjx.__file__)) / "test_data" / "shadow_hand" / "right_hand.xml"


SHADOW = _shadow_path()
needs_shadow = pytest.mark.skipif(not SHADOW.exists(), reason=f"needs {SHADOW}")


# ----------------------------------------------------------------------------- stand-ins
class Shape(NamedTuple):
    """A stand-in object: only ``geometry()``."""

    geom: ObjectGeometry

    def geometry(self) -> ObjectGeometry:
        return self.geom


def shape(kind, position=(0.0, 0.0, 0.0), rotation=None, **dims) -> Shape:
    """A primitive stand-in (inches, hand frame) with a drawable triangle surface."""
    pos = np.asarray(position, float)
    rot = np.eye(3) if rotation is None else np.asarray(rotation, float)
    if kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=dims["radius"])
        vol = 4 / 3 * np.pi * dims["radius"] ** 3
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=dims["radius"], height=dims["height"])
        vol = np.pi * dims["radius"] ** 2 * dims["height"]
    elif kind == "capsule":
        m = trimesh.creation.capsule(radius=dims["radius"], height=dims["height"])
        vol = np.pi * dims["radius"] ** 2 * dims["height"] + 4 / 3 * np.pi * dims["radius"] ** 3
    elif kind == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=2)
        m.apply_scale(dims["radii"])
        vol = 4 / 3 * np.pi * float(np.prod(dims["radii"]))
    else:
        raise ValueError(kind)
    verts = np.asarray(m.vertices) @ rot.T + pos
    return Shape(ObjectGeometry(kind, pos, rot, {k: np.asarray(v, float) for k, v in
                                                 dims.items()},
                                verts, [list(f) for f in m.faces], f"{kind} stand-in",
                                volume=float(vol)))


def read_pieces(path: Path) -> list[np.ndarray]:
    """The ``o`` groups of an OBJ file as vertex arrays (file units)."""
    verts, groups = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "o":
            groups.append(set())
        elif parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            if not groups:
                groups.append(set())
            groups[-1].update(int(p.split("/")[0]) - 1 for p in parts[1:])
    verts = np.asarray(verts)
    return [verts[sorted(g)] for g in groups if g]


def mesh_shape(path: Path, position, size_in: float = 1.5) -> Shape:
    """A mesh stand-in: the OBJ's convex pieces scaled to ``size_in`` across, centred at
    ``position`` (in)."""
    from scipy.spatial import ConvexHull

    pieces = read_pieces(path)
    allv = np.concatenate(pieces)
    centre = 0.5 * (allv.min(0) + allv.max(0))
    scale = size_in / float(np.max(allv.max(0) - allv.min(0)))
    pieces = [(p - centre) * scale + np.asarray(position, float) for p in pieces]
    surf = trimesh.util.concatenate([trimesh.convex.convex_hull(p) for p in pieces])
    volume = float(sum(ConvexHull(p).volume for p in pieces))
    return Shape(ObjectGeometry("mesh", np.asarray(position, float), np.eye(3), {},
                                np.asarray(surf.vertices), [list(f) for f in surf.faces],
                                f"mesh {path.name}", pieces=tuple(pieces), volume=volume,
                                source={"file": str(path), "scale": scale}))


def finger_chains(model, root: str) -> list[tuple[list[str], str]]:
    """Per leaf body below ``root``: (hinge joint names root -> leaf, leaf body name)."""
    rid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root)
    parents = model.body_parentid
    leaves = [b for b in range(model.nbody) if b not in set(parents[1:])]
    chains = []
    for leaf in leaves:
        path, b = [], leaf
        while b not in (rid, 0):
            path.append(b)
            b = parents[b]
        if b != rid:
            continue
        joints = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                  for body in reversed(path) for j in range(model.njnt)
                  if model.jnt_bodyid[j] == body
                  and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        if joints:
            chains.append((joints, mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, leaf)))
    return chains


def allegro_hand(couplings=()):
    """A ``Hand`` for the Allegro model: fingers from :func:`finger_chains`, fingertip = the
    centre of the far end of the leaf body's collision capsule (its radius), arrays in the
    palm frame (in) at the zero pose (link frames aligned with the palm's there)."""
    model = mujoco.MjModel.from_xml_path(str(ALLEGRO))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "palm")
    t, r = data.xpos[root], data.xmat[root].reshape(3, 3)
    local = lambda p: r.T @ (p - t) / IN
    chains = finger_chains(model, "palm")
    fingers = []
    for joints, leaf in chains:
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joints]
        anchors = np.array([local(data.xanchor[j]) for j in ids])
        axes = np.array([r.T @ data.xaxis[j] for j in ids])
        lid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, leaf)
        g = [g for g in range(model.ngeom) if model.geom_bodyid[g] == lid][0]
        half = model.geom_size[g, 1] * data.geom_xmat[g].reshape(3, 3)[:, 2]
        ends = [local(data.geom_xpos[g] + s * half) for s in (1, -1)]
        tip = max(ends, key=lambda e: np.linalg.norm(e - anchors[-1]))
        fingers.append(Finger(
            base_position=anchors[0], joint_axes=axes,
            joint_offsets=np.concatenate([np.zeros((1, 3)), np.diff(anchors, axis=0)]),
            tip_offset=tip - anchors[-1], lower=model.jnt_range[ids, 0],
            upper=model.jnt_range[ids, 1], link_radius=0.4,
            fingertip_radius=model.geom_size[g, 0] / IN))
    hand = hand_from_fingers(fingers)
    info = HandInfo(name="allegro", model_path=str(ALLEGRO), root_body="palm",
                    joint_names=tuple(tuple(j) for j, _ in chains),
                    fingertip_names=tuple(leaf for _, leaf in chains),
                    couplings=tuple(couplings))
    return hand._replace(info=info)


def allegro_variant(spec, path: Path):
    """:func:`allegro_hand` on ``spec`` (an edited Allegro model), written to ``path``."""
    path.write_text(spec.to_xml())
    hand = allegro_hand()
    return hand._replace(info=hand.info.__class__(**{**hand.info.__dict__,
                                                     "model_path": str(path)}))


def shadow_info(wrist=(0.3, -0.2)) -> HandInfo:
    model = mujoco.MjModel.from_xml_path(str(SHADOW))
    chains = finger_chains(model, "rh_palm")
    J = max(len(j) for j, _ in chains)
    names = tuple(tuple([None] * (J - len(j)) + j) for j, _ in chains)
    return HandInfo(name="shadow", model_path=str(SHADOW), root_body="rh_palm",
                    joint_names=names, fingertip_names=tuple(leaf for _, leaf in chains),
                    fixed_joints=(("rh_WRJ1", wrist[0]), ("rh_WRJ2", wrist[1])))


class InfoOnly(NamedTuple):
    """A hand of which the physics reads only ``info``."""

    info: HandInfo


# ----------------------------------------------------------------------------- joint mapping
def test_joint_targets_couplings_and_fixed():
    info = HandInfo(joint_names=(("a0", "a1", "a2"), (None, "b1", "b2")),
                    couplings=(Coupling(0, 2, 1, scale=0.5, offset=0.1),),
                    fixed_joints=(("wrist", 0.25),))
    q = np.array([[0.2, 0.4, 0.0], [0.0, -0.3, 0.6]])
    got = P.joint_targets(InfoOnly(info), q)
    assert got == pytest.approx({"a0": 0.2, "a1": 0.4, "a2": 0.1 + 0.5 * 0.4, "b1": -0.3,
                                 "b2": 0.6, "wrist": 0.25})


# ----------------------------------------------------------------------------- objects
KINDS = {
    "box": None,
    "sphere": dict(radius=0.5),
    "cylinder": dict(radius=0.5, height=1.2),
    "capsule": dict(radius=0.5, height=1.2),
    "ellipsoid": dict(radii=(0.5, 0.7, 0.9)),
}


def _kind(kind, position):
    if kind == "box":
        from jaxgrasp.objects import Box

        return Box(size=(1.0, 1.0, 1.0), position=position)
    return shape(kind, position, **KINDS[kind])


@pytest.mark.parametrize("kind", list(KINDS))
def test_each_primitive_collides_with_a_fingertip(kind):
    """Salisbury fingertip sphere (r 0.375 in) overlapping each primitive's +-x side by
    0.05 in: one contact of that depth (CPU MuJoCo collides every pair), mass 0.1 kg."""
    hand = salisbury_hand()
    tip = np.array([-1.0, 0.75, 2.0 + 1.414])  # finger 1 at zero angles
    obj = _kind(kind, tip + [0.375 + 0.5 - 0.05, 0.0, 0.0])
    m = P.model_from_hand(hand, obj, free_object=False)
    d = P.posed_data(m, hand, np.zeros((3, 3)))
    og = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object")
    tg = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "f0_tip")
    assert m.geom_type[og] == P._PRIMITIVES[kind]
    assert m.body_mass[m.geom_bodyid[og]] == pytest.approx(0.1, rel=1e-6)
    pairs = [c for c in d.contact[:d.ncon] if {int(c.geom1), int(c.geom2)} == {og, tg}]
    assert len(pairs) >= 1
    assert -min(c.dist for c in pairs) == pytest.approx(0.05 * IN, rel=0.05)
    c = pairs[0]
    np.testing.assert_allclose(c.friction[:2], [0.6, 0.6])
    assert c.dim == 4


def test_sphere_mass_and_inertia_from_its_shape():
    hand = salisbury_hand()
    obj = shape("sphere", (0.0, 0.0, 2.6), radius=0.5)
    m = P.model_from_hand(hand, obj)
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
    r = 0.5 * IN
    assert m.body_mass[b] == pytest.approx(0.1)
    np.testing.assert_allclose(m.body_inertia[b], 0.4 * 0.1 * r * r, rtol=1e-6)
    assert m.jnt_type[m.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE
    np.testing.assert_allclose(m.body_pos[b], np.array([0, 0, 2.6]) * IN)
    assert m.opt.timestep == 0.004 and not np.any(m.opt.gravity)


@pytest.mark.skipif(not RANDOM_OBJ.exists(), reason=f"needs {RANDOM_OBJ}")
def test_mesh_pieces_become_mesh_geoms():
    path = sorted(RANDOM_OBJ.glob("*.obj"))[0]
    obj = mesh_shape(path, (0.0, 0.0, 2.6))
    pieces = obj.geometry().pieces
    m = P.model_from_hand(salisbury_hand(), obj)
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == b]
    assert len(geoms) == len(pieces) == m.nmesh
    assert all(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH for g in geoms)
    assert m.body_mass[b] == pytest.approx(0.1, rel=1e-3)
    # the body's centre of mass is the pieces' volume-weighted centroid, in metres
    lo = np.min([p.min(0) for p in pieces], axis=0) * IN
    hi = np.max([p.max(0) for p in pieces], axis=0) * IN
    com = m.body_pos[b] + m.body_ipos[b]
    assert np.all(com > lo) and np.all(com < hi)


def test_salisbury_with_a_sphere_runs_the_hold_test():
    """The built-in hand with a non-box object goes through the MjSpec path."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_physics import pinch

    hand = salisbury_hand()
    obj = shape("sphere", (0.0, 0.0, 2.6), radius=0.5)
    job = P._job(hand, obj, pinch(), P.ValidationConfig())
    assert isinstance(job, P.ModelJob)
    job = pickle.loads(pickle.dumps(job))
    res = P._run_job(job)
    assert set(res.directions) == set(P.DIRECTIONS)
    assert res.fingers_in_contact == 3 and res.stable
    assert res.success  # verified: the box pinch also holds a sphere of its width
    json.dumps(res.to_dict())


# ----------------------------------------------------------------------------- Allegro
@needs_allegro
def test_allegro_fingertips_where_the_model_says():
    from jaxgrasp.kinematics import forward_kinematics

    hand = allegro_hand()
    m = P.model_from_hand(hand)
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(hand.lower), np.asarray(hand.upper)
    palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "palm")
    for _ in range(3):
        q = lo + (hi - lo) * rng.random(lo.shape)
        d = P.posed_data(m, hand, q)
        t, r = d.xpos[palm], d.xmat[palm].reshape(3, 3)
        kin = forward_kinematics(hand, q.astype(np.float32))
        for f, tipname in enumerate(hand.info.fingertip_names):
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, tipname)
            g = [g for g in range(m.ngeom) if m.geom_bodyid[g] == b][0]
            half = m.geom_size[g, 1] * d.geom_xmat[g].reshape(3, 3)[:, 2]
            ends = [r.T @ (d.geom_xpos[g] + s * half - t) / IN for s in (1, -1)]
            err = min(np.linalg.norm(e - np.asarray(kin.fingertips[f])) for e in ends)
            assert err < 1e-4
        # the actuators' targets are the joint angles
        for a in range(m.nu):
            j = m.actuator_trnid[a, 0]
            lo_c, hi_c = m.actuator_ctrlrange[a]
            assert d.ctrl[a] == pytest.approx(np.clip(d.qpos[m.jnt_qposadr[j]], lo_c, hi_c))


@needs_allegro
def test_fingertip_bodies_take_the_geoms_welded_below_them():
    """``from_mjcf`` names the Allegro fingertips by their distal bodies (``ff_distal``),
    whose fingertip capsule sits on a child body without a joint (``ff_tip``): the hold
    test's fingertip geoms are the distal body's rigid part, the capsule that carries the
    fingertip sphere among them (its far end-cap centre at the fingertip)."""
    from jaxgrasp.kinematics import forward_kinematics
    from jaxgrasp.mjcf import from_mjcf

    hand = from_mjcf(str(ALLEGRO))
    assert hand.info.fingertip_names[0] == "ff_distal"
    m = P.model_from_hand(hand)
    sc = P._scene_index(m, P.hand_desc(hand))
    q = (np.asarray(hand.lower) + np.asarray(hand.upper)) / 2
    d = P.posed_data(m, hand, q)
    t, r = P.root_pose(m, d, hand)
    kin = forward_kinematics(hand, q.astype(np.float32))
    for f, finger in enumerate(sc.fingers):
        bodies = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])
                  for g in finger.tip_geoms}
        assert bodies == {hand.info.fingertip_names[f], hand.info.fingertip_names[f][:3]
                          + "tip"}
        caps = [g for g in finger.tip_geoms if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
        half = m.geom_size[caps[0], 1] * d.geom_xmat[caps[0]].reshape(3, 3)[:, 2]
        ends = [r.T @ (d.geom_xpos[caps[0]] + s * half - t) / IN for s in (1, -1)]
        assert min(np.linalg.norm(e - np.asarray(kin.fingertips[f])) for e in ends) < 1e-3


ALLEGRO_CLOSED = np.array([[0.0, 0.9, 0.5, 0.4], [0.0, 0.9, 0.5, 0.4], [0.0, 0.9, 0.5, 0.4],
                           [1.2, 0.5, 0.3, 0.3]])


@needs_allegro
def test_allegro_sphere_pipeline():
    """A hand-made closed hand and a sphere at its fingertips' centroid touching the nearest
    one: the pipeline runs and reports six directions, finite penetrations, a JSON-able dict
    (no verdict asserted: this hand-made grasp is not one that holds)."""
    from jaxgrasp.kinematics import forward_kinematics

    hand = allegro_hand()
    tips = np.asarray(forward_kinematics(hand, ALLEGRO_CLOSED.astype(np.float32)).fingertips)
    centre = tips.mean(0)
    radius = float(np.min(np.linalg.norm(tips - centre, axis=1))) - 0.47  # tip r 0.472 in
    obj = shape("sphere", centre, radius=radius)
    m = P.model_from_hand(hand, obj, ALLEGRO_CLOSED)
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
    palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "palm")
    d = P.posed_data(m, hand, ALLEGRO_CLOSED)
    r = d.xmat[palm].reshape(3, 3)
    np.testing.assert_allclose(r.T @ (d.xpos[b] - d.xpos[palm]) / IN, centre, atol=1e-6)
    assert m.body_mass[b] == pytest.approx(0.1)
    res = P.validate_grasp(hand, obj, ALLEGRO_CLOSED)
    assert set(res.directions) == set(P.DIRECTIONS)
    for v in (res.max_penetration, res.max_penetration_squeezed, res.hand_hand_penetration):
        assert np.isfinite(v) and v >= 0
    assert res.max_penetration < 0.01 and res.fingers_in_contact_grasp >= 1
    assert np.shape(res.squeeze_targets) == ALLEGRO_CLOSED.shape
    json.dumps(res.to_dict())
    # a larger sphere: the verdict names the body of the deepest contact, as MuJoCo lists it
    obj = shape("sphere", centre, radius=radius + 0.15)
    m = P.model_from_hand(hand, obj, ALLEGRO_CLOSED)
    d = P.posed_data(m, hand, ALLEGRO_CLOSED)
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
    depth, body = max((-c.dist, int(m.geom_bodyid[c.geom2 if m.geom_bodyid[c.geom1] == b
                                                   else c.geom1]))
                      for c in d.contact[:d.ncon]
                      if (m.geom_bodyid[c.geom1] == b) != (m.geom_bodyid[c.geom2] == b))
    res = P.validate_grasp(hand, obj, ALLEGRO_CLOSED)
    assert depth > 0.001 and res.max_penetration == pytest.approx(depth / IN, rel=1e-6)
    assert res.max_penetration_body == mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body)


@needs_allegro
def test_tendon_actuator_target_is_the_tendon_length(tmp_path):
    spec = mujoco.MjSpec.from_file(str(ALLEGRO))
    tendon = spec.add_tendon(name="ff_coupled")
    tendon.wrap_joint("ffj2", 1.0)
    tendon.wrap_joint("ffj3", 0.5)
    act = spec.add_actuator(name="ff_tendon", target="ff_coupled",
                            trntype=mujoco.mjtTrn.mjTRN_TENDON)
    act.set_to_position(kp=1.0)
    hand = allegro_variant(spec, tmp_path / "allegro_tendon.xml")
    m = P.model_from_hand(hand)
    d = P.posed_data(m, hand, ALLEGRO_CLOSED)
    a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "ff_tendon")
    assert d.ctrl[a] == pytest.approx(ALLEGRO_CLOSED[0, 2] + 0.5 * ALLEGRO_CLOSED[0, 3])
    # the balanced squeeze's servo stiffness of the first finger: its four joint servos
    # (kp 1) plus the tendon servo's kp c c^T over the two joints it spans
    stiffness = P._finger_stiffness(m, P._scene_index(m, P.hand_desc(hand)), 0)
    tendon = np.zeros((4, 4))
    tendon[2:, 2:] = np.outer([1.0, 0.5], [1.0, 0.5])
    np.testing.assert_allclose(stiffness, np.eye(4) + tendon)


def test_model_kp_sets_every_position_servo_and_nothing_else(tmp_path):
    """``ValidationConfig(model_kp=)`` gives the scene's position servos that gain (force
    ``kp (ctrl - q)``: gain and bias together); ``None`` keeps the model's own; a motor stays."""
    spec = mujoco.MjSpec.from_file(str(ALLEGRO))
    spec.add_actuator(name="ff_motor", target="ffj0", trntype=mujoco.mjtTrn.mjTRN_JOINT)
    desc = P.hand_desc(allegro_variant(spec, tmp_path / "allegro_motor.xml"))
    own = P.scene_spec(desc).compile()
    kp2 = P.scene_spec(desc, config=P.ValidationConfig(model_kp=2.0)).compile()
    motor = mujoco.mj_name2id(own, mujoco.mjtObj.mjOBJ_ACTUATOR, "ff_motor")
    servos = [a for a in range(own.nu) if a != motor]
    assert len(servos) == 16
    np.testing.assert_array_equal(own.actuator_gainprm[servos, 0], 1.0)  # Menagerie's kp
    np.testing.assert_array_equal(kp2.actuator_gainprm[servos, 0], 2.0)
    np.testing.assert_array_equal(kp2.actuator_biasprm[servos, 1], -2.0)
    np.testing.assert_array_equal(kp2.actuator_gainprm[motor], own.actuator_gainprm[motor])
    np.testing.assert_array_equal(kp2.actuator_biasprm[motor], own.actuator_biasprm[motor])


# ----------------------------------------------------------------------------- Shadow
@needs_shadow
def test_shadow_scene_fixed_wrist_and_object_pose():
    info = shadow_info(wrist=(0.3, -0.2))
    hand = InfoOnly(info)
    F, J = len(info.joint_names), len(info.joint_names[0])
    q = np.zeros((F, J))
    obj = shape("capsule", (0.5, -1.5, 3.0), radius=0.6, height=1.0)
    m = P.model_from_hand(hand, obj, q)
    assert not any(m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
                   for j in range(m.njnt) if m.jnt_bodyid[j] != m.nbody - 1)
    d = P.posed_data(m, hand, q)
    palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "rh_palm")
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
    r = d.xmat[palm].reshape(3, 3)
    np.testing.assert_allclose(r.T @ (d.xpos[b] - d.xpos[palm]) / IN, [0.5, -1.5, 3.0],
                               atol=1e-9)
    for name, angle in info.fixed_joints:  # held by their own actuators
        a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "rh_A_" + name.removeprefix("rh_"))
        assert d.ctrl[a] == pytest.approx(angle)
    # every finger's geoms are found on its chain; the distal meshes are its fingertip
    sc = P._scene_index(m, P.hand_desc(hand))
    assert sorted(set(sc.geom_finger[sc.hand_geoms]) - {-1}) == list(range(F))
    assert all(len(f.tip_geoms) >= 1 for f in sc.fingers)


# ----------------------------------------------------------------------------- result.json
def test_result_json_with_a_sphere_is_rebuilt_and_validated(tmp_path):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_physics import pinch

    from jaxgrasp.validate import load_grasp, main

    path = tmp_path / "r.json"
    path.write_text(json.dumps({
        "hand": {"name": "salisbury"}, "joint_angles": pinch().tolist(),
        "object": {"type": "sphere", "radius": 0.5, "position": [0, 0, 2.6],
                   "rotation": np.eye(3).tolist(), "unit": "inch"}}))
    hand, obj, q = load_grasp(path)
    g = obj.geometry()
    assert g.kind == "sphere" and float(g.dims["radius"]) == 0.5
    assert main([str(path)]) == 0  # the same grasp as test_salisbury_with_a_sphere_...
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"joint_angles": pinch().tolist(),
                               "object": {"type": "torus", "position": [0, 0, 2]}}))
    assert main([str(bad)]) == 2


@needs_allegro
def test_result_json_with_a_model_hand_uses_from_mjcf(tmp_path, monkeypatch):
    """The seam: ``hand.model_path`` is rebuilt by ``jaxgrasp.mjcf.from_mjcf`` (stood in
    here), the grasp read from ``joints`` {name: angle}."""
    import sys
    import types

    from jaxgrasp.validate import load_grasp, validate_result

    calls = []

    def from_mjcf(path, fingertips=None):
        calls.append((path, fingertips))
        return allegro_hand()

    monkeypatch.setitem(sys.modules, "jaxgrasp.mjcf", types.SimpleNamespace(from_mjcf=from_mjcf))
    hand = allegro_hand()
    joints = P.joint_targets(hand, ALLEGRO_CLOSED)
    record = {"hand": {"name": "allegro", "model_path": str(ALLEGRO),
                       "fingertips": list(hand.info.fingertip_names)},
              "joints": joints,
              "object": {"type": "capsule", "radius": 0.8, "height": 1.0,
                         "position": [3.0, 0.0, 2.0], "unit": "inch"}}
    h, obj, q = load_grasp(record)
    assert calls == [(str(ALLEGRO), list(hand.info.fingertip_names))]
    record_main = dict(record, hand={"name": "allegro", "model_file": str(ALLEGRO),
                                     "fingertips": list(hand.info.fingertip_names)})
    load_grasp(record_main)  # the key the integrator's result record uses
    assert len(calls) == 2
    np.testing.assert_allclose(q, ALLEGRO_CLOSED)
    rep = validate_result(record)
    assert set(rep["directions"]) == set(P.DIRECTIONS) and "verdict" in rep


def test_validate_many_takes_any_object_and_its_jobs_pickle():
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_physics import BOX, pinch

    from jaxgrasp.objects import Box

    hand = salisbury_hand()
    grasps = [(hand, Box(**BOX), pinch()), (hand, shape("sphere", (0, 0, 2.6), radius=0.5),
                                            pinch())]
    cfg = P.ValidationConfig()
    for g in grasps:  # what a worker process receives
        pickle.loads(pickle.dumps(P._job(*g, cfg)))
    res = P.validate_many(grasps, processes=1)
    assert [r.success for r in res] == [True, True]
    assert res[0].to_dict() == P.validate_grasp(*grasps[0]).to_dict()


def test_builtin_hand_read_as_a_model_agrees_with_the_mjcf_text_path(tmp_path):
    """The Salisbury hand's MJCF written to a file and read back as a "model hand" (its own
    actuators, nearest-point squeeze, MjSpec object) gives the text path's verdicts."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_physics import BOX, OPEN, pinch

    from jaxgrasp.objects import Box

    hand = salisbury_hand()
    path = tmp_path / "salisbury.xml"
    path.write_text(P.hand_mjcf(hand, None))
    info = HandInfo(name="salisbury-file", model_path=str(path), root_body="hand",
                    joint_names=tuple(tuple(f"f{i}_j{j}" for j in range(3)) for i in range(3)),
                    fingertip_names=tuple(f"f{i}_tip" for i in range(3)))
    as_model = hand._replace(info=info)
    box = Box(**BOX)
    balanced = P.ValidationConfig(squeeze="balanced")
    a, b = P.validate_grasp(hand, box, pinch(), balanced), P.validate_grasp(as_model, box,
                                                                            pinch(), balanced)
    assert a.squeeze_kind == b.squeeze_kind == "balanced" and a.success and b.success
    np.testing.assert_allclose(b.squeeze_targets, a.squeeze_targets, atol=1e-3)
    for q, holds in ((pinch(), True), (OPEN, False)):
        a, b = P.validate_grasp(hand, box, q), P.validate_grasp(as_model, box, q)
        assert a.success == b.success == holds
        assert a.fingers_in_contact == b.fingers_in_contact
        if holds:
            for k in P.DIRECTIONS:
                assert b.directions[k].displacement == pytest.approx(
                    a.directions[k].displacement, rel=0.5)
            np.testing.assert_allclose(b.squeeze_targets, a.squeeze_targets, atol=0.05)


def test_the_scene_takes_the_protocols_solver_whatever_the_model_sets(tmp_path):
    """A model file tuned for MJX (one solver iteration, as mujoco-mjx's Shadow hand sets)
    is simulated with the protocol's solver: MuJoCo's defaults, as the built-in hand's text."""
    hand = salisbury_hand()
    text = P.hand_mjcf(hand, None)
    assert 'iterations="100"' in text
    path = tmp_path / "one_iteration.xml"
    path.write_text(text.replace('iterations="100" ls_iterations="50"',
                                 'iterations="1" ls_iterations="4"'))
    assert mujoco.MjModel.from_xml_path(str(path)).opt.iterations == 1
    info = HandInfo(name="one-iteration", model_path=str(path), root_body="hand",
                    joint_names=tuple(tuple(f"f{i}_j{j}" for j in range(3)) for i in range(3)),
                    fingertip_names=tuple(f"f{i}_tip" for i in range(3)))
    model = P.scene_spec(P.hand_desc(hand._replace(info=info))).compile()
    default = mujoco.MjModel.from_xml_string("<mujoco/>").opt
    cfg = P.ValidationConfig()
    assert model.opt.iterations == cfg.solver_iterations == default.iterations
    assert model.opt.ls_iterations == cfg.ls_iterations == default.ls_iterations
    assert model.opt.tolerance == cfg.solver_tolerance == default.tolerance


@needs_allegro
def test_a_free_joint_at_the_root_is_removed(tmp_path):
    spec = mujoco.MjSpec.from_file(str(ALLEGRO))
    spec.body("palm").add_freejoint(name="palm_free")
    path = tmp_path / "allegro_free.xml"
    path.write_text(spec.to_xml())
    hand = allegro_hand()
    hand = hand._replace(info=hand.info.__class__(**{**hand.info.__dict__,
                                                     "model_path": str(path)}))
    obj = shape("sphere", (2.0, 0.0, 2.0), radius=0.5)
    m = P.model_from_hand(hand, obj)
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "palm_free") < 0
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "object_free") >= 0
    assert m.nq == 16 + 7


#: A three-finger Allegro grasp of a sphere (index, middle, thumb; ring straight), found by
#: a short random search with this module's stand-ins; it holds with friction 1.0 (worst
#: displacement ~1.0 cm, rotation ~10 deg with MuJoCo 4.1), not with the default 0.6.
ALLEGRO_SPHERE_Q = np.array([[-0.0455, 1.0588, 0.1918, 1.1256], [-0.2256, 1.1291, 0.9216, 0.8397],
                             [0.0, -0.1, 0.0, 0.0], [0.3693, 0.5582, 1.2377, 1.2881]])
ALLEGRO_SPHERE = dict(position=(2.9951, 0.85, 0.19), radius=1.2626)


@needs_allegro
def test_allegro_three_finger_sphere_grasp_holds_with_friction_one():
    hand = allegro_hand()
    obj = shape("sphere", ALLEGRO_SPHERE["position"], radius=ALLEGRO_SPHERE["radius"])
    res = P.validate_grasp(hand, obj, ALLEGRO_SPHERE_Q, P.ValidationConfig(friction=(1.0, 0.02)))
    assert res.fingers_in_contact == 3 and res.stable
    assert res.success, res.verdict()
