"""MuJoCo physics: MJCF-kinematics agreement, the hold test, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from jaxgrasp import physics as P  # noqa: E402
from jaxgrasp.hands import salisbury_hand  # noqa: E402
from jaxgrasp.objects import Box  # noqa: E402
from jaxgrasp.validate import load_grasp, main, validate_result  # noqa: E402

L1, L2, RT = 2.0, 1.414, 0.375  # Salisbury defaults (in)
BOX = dict(size=[1.0, 2.0, 1.0], position=[0.0, 0.0, 2.6])


def planar_ik(u, v):
    """Proximal/distal angles putting a 2-link finger's tip at (u along flexion, v up)."""
    c = (u * u + v * v - L1 * L1 - L2 * L2) / (2 * L1 * L2)
    t2 = np.arccos(np.clip(c, -1.0, 1.0))
    t1 = np.arctan2(u, v) - np.arctan2(L2 * np.sin(t2), L1 + L2 * np.cos(t2))
    return t1, t2


def pinch(box_x=1.0, z=2.6, pen=0.0):
    """Fingers 1, 2 on the box's -x face, the thumb on its +x face, fingertip spheres
    touching (``pen`` > 0: penetrating by ``pen`` in)."""
    tx = box_x / 2 + RT - pen
    q = np.zeros((3, 3))
    q[0, 1:] = q[1, 1:] = planar_ik(-tx + 1.0, z)   # finger bases at x = -1
    q[2, 1:] = planar_ik(1.0 - tx, z)                 # thumb base at x = +1, flexes to -x
    return q


OPEN = np.array([[0.0, -0.6, 0.0], [0.0, -0.6, 0.0], [0.0, -0.6, 0.0]])  # leaning away


@pytest.fixture(scope="module")
def hand():
    return salisbury_hand()


@pytest.fixture(scope="module")
def box():
    return Box(**BOX)


def test_mjcf_structure_and_units(hand, box):
    xml = P.hand_mjcf(hand, box, q=pinch())
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.nu == 9 and m.njnt == 10 and m.nq == 9 + 7  # 9 hinges + object free joint
    assert m.opt.timestep == 0.004 and m.opt.impratio == 10
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and not np.any(m.opt.gravity)
    tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "f0_tip")
    link = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "f0_link1")
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object")
    assert m.geom_size[tip, 0] == pytest.approx(0.375 * 0.0254)
    assert m.geom_type[link] == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert m.geom_size[link, 0] == pytest.approx(0.3 * 0.0254)
    assert m.geom_size[link, 1] == pytest.approx(1.0 * 0.0254)  # half of the 2 in link
    np.testing.assert_allclose(m.geom_size[obj], np.array(BOX["size"]) / 2 * 0.0254)
    assert m.body_mass[m.geom_bodyid[obj]] == pytest.approx(0.1)
    np.testing.assert_allclose(m.geom_friction[obj][:2], [0.6, 0.02])
    assert m.geom_condim[obj] == 4
    lo = m.jnt_range[m.actuator_trnid[:, 0]]
    np.testing.assert_allclose(lo[:, 0], np.asarray(hand.lower).ravel(), atol=1e-6)
    np.testing.assert_allclose(lo[:, 1], np.asarray(hand.upper).ravel(), atol=1e-6)
    # qpos addresses are looked up by name, never assumed
    idx = P._index(m)
    assert idx.obj_qadr >= 0 and sorted(idx.qadr.ravel()) == list(range(9))


def test_mujoco_and_jaxgrasp_agree_on_every_position(hand):
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(hand.lower), np.asarray(hand.upper)
    qs = np.concatenate([lo + (hi - lo) * rng.random((24, 3, 3)), pinch()[None],
                         np.zeros((1, 3, 3)), lo[None], hi[None]])
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array(
        [[1, 0, 0], [0, c, -s], [0, s, c]])
    box = Box(size=[0.8, 1.1, 1.7], position=[0.3, -0.2, 2.4], rotation=rot)
    err = P.check_positions(hand, qs, box)
    assert set(err) >= {"joint_positions", "fingertips", "segment_starts", "segment_ends",
                        "distal_directions", "object_position", "object_rotation"}
    for k, e in err.items():
        assert e < 2e-5, (k, e)  # inches (float32 kinematics vs float64 MuJoCo)


def test_pinch_grasp_holds(hand, box):
    r = P.validate_grasp(hand, box, pinch())
    assert r.success, r.verdict()
    assert set(r.directions) == set(P.DIRECTIONS)
    for d in r.directions.values():
        assert d.passed and d.displacement < 0.01 and d.rotation < 10
    assert r.fingers_in_contact == 3 and r.fingers_in_contact_grasp == 3
    assert r.max_penetration < 0.01 and r.stable
    d = r.to_dict()
    assert {"success", "directions", "max_penetration", "fingers_in_contact"} <= set(d)
    json.dumps(d)


def _object_wrench(model, data, obj_geom, obj_body):
    """(sum of normal forces, net force [3], net torque [3] about the centre of mass) of the
    contacts on the object, N and N m, from MuJoCo's contact forces."""
    total, force, torque = 0.0, np.zeros(3), np.zeros(3)
    for i in range(data.ncon):
        c = data.contact[i]
        if obj_geom not in (c.geom1, c.geom2):
            continue
        f6 = np.zeros(6)
        mujoco.mj_contactForce(model, data, i, f6)
        f = c.frame.reshape(3, 3).T @ f6[:3] * (-1.0 if c.geom1 == obj_geom else 1.0)
        total += f6[0]
        force += f
        torque += np.cross(c.pos - data.xipos[obj_body], f)
    return total, force, torque


def test_balanced_squeeze_presses_with_the_asked_force_in_equilibrium(hand, box):
    """The balanced squeeze's targets, held against the object fixed in place, give contact
    forces (MuJoCo's) whose normal parts sum to ``squeeze_force`` and whose net force and
    torque on the object vanish; the free object hardly moves in the squeeze, and holds."""
    cfg = P.ValidationConfig(squeeze="balanced")
    r = P.validate_grasp(hand, box, pinch(), cfg)
    assert r.squeeze_kind == "balanced" and r.success, r.verdict()
    assert r.squeeze_displacement < 1e-4  # m
    assert r.to_dict()["squeeze_kind"] == "balanced"
    m = P.model_from(hand, box, free_object=False, config=cfg)
    d = mujoco.MjData(m)
    idx = P._index(m)
    P._set_hand(m, d, idx, pinch())
    d.ctrl[idx.act.ravel()] = np.ravel(r.squeeze_targets)
    mujoco.mj_step(m, d, nstep=500)
    total, force, torque = _object_wrench(m, d, idx.obj_geom, idx.obj_body)
    assert total == pytest.approx(cfg.squeeze_force, rel=0.02)
    assert np.linalg.norm(force) < 0.01 * total
    assert np.linalg.norm(torque) < 0.01 * total * 0.0254  # N m, against 1 in of lever


def test_balanced_squeeze_needs_two_touching_fingertips(hand, box):
    q = OPEN.copy()
    q[2] = pinch()[2]  # only the thumb touches: nothing to balance it, the depth squeeze
    r = P.validate_grasp(hand, box, q, P.ValidationConfig(squeeze="balanced"))
    assert r.squeeze_kind == "depth" and not r.success
    assert P.validate_grasp(hand, box, pinch()).squeeze_kind == "depth"  # the default


@pytest.mark.parametrize("bad", [dict(squeeze="hard"), dict(squeeze_force=0.0),
                                 dict(squeeze_force=float("nan")), dict(squeeze_friction=-1.0)])
def test_bad_squeeze_settings_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        P.ValidationConfig(**bad)


def test_a_diverging_simulation_never_holds(hand, box):
    """MuJoCo resets a diverging simulation to its start, where the object has not moved: the
    verdict must still be a failure (a force far beyond any contact's strength diverges)."""
    r = P.validate_grasp(hand, box, pinch(), config=P.ValidationConfig(force_per_mass=1e14))
    assert not r.stable and not r.success
    assert not any(d.passed for d in r.directions.values())


def test_open_hand_fails(hand, box):
    r = P.validate_grasp(hand, box, OPEN)
    assert not r.success
    assert r.fingers_in_contact == 0 and r.max_penetration == 0
    assert sum(not d.passed for d in r.directions.values()) == 6
    # a free 0.1 kg body under 1 N for 2 s travels a * t^2 / 2 = 20 m (unless it hits a link)
    assert max(d.displacement for d in r.directions.values()) == pytest.approx(20.0, rel=0.01)


def test_single_finger_fails(hand, box):
    q = OPEN.copy()
    q[2] = pinch()[2]  # only the thumb touches
    r = P.validate_grasp(hand, box, q)
    assert not r.success and r.fingers_in_contact_grasp == 1


def test_penetration_is_reported(hand, box):
    r = P.validate_grasp(hand, box, pinch(pen=0.05))
    assert r.max_penetration == pytest.approx(0.05, abs=2e-3)
    q = pinch()
    q[2] = pinch(pen=0.05)[2]  # only the thumb sinks in: the verdict names its body
    r = P.validate_grasp(hand, box, q)
    assert r.max_penetration == pytest.approx(0.05, abs=2e-3)
    assert r.max_penetration_body == "f2_link2" and "f2_link2" in r.verdict()
    assert r.to_dict()["max_penetration_body"] == "f2_link2"


def _result_json(path, q, **extra):
    data = {"joint_angles": np.asarray(q).tolist(), "hand": "salisbury",
            "object": {"type": "box", "size": BOX["size"], "position": BOX["position"],
                       "rotation": np.eye(3).tolist()},
            "fitness": 1.0, "feasible": True}
    data.update(extra)
    path.write_text(json.dumps(data))
    return path


def test_cli_writes_json_and_exit_codes(tmp_path, capsys):
    good = _result_json(tmp_path / "good.json", pinch())
    out = tmp_path / "report.json"
    assert main([str(good), "--json", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("HOLDS") and "\n" not in line
    rep = json.loads(out.read_text())
    assert rep["success"] is True and rep["fingers_in_contact"] == 3
    assert set(rep["directions"]) == set(P.DIRECTIONS)
    assert set(rep["directions"]["+x"]) == {"passed", "displacement", "rotation"}
    bad = _result_json(tmp_path / "bad.json", OPEN)
    assert main([str(bad)]) == 1
    assert capsys.readouterr().out.startswith("FAILS")
    assert validate_result(json.loads(good.read_text()))["success"]
    assert main([str(good), "--squeeze", "balanced", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["squeeze_kind"] == rep["config"]["squeeze"] == "balanced"
    assert rep["config"]["squeeze_force"] == P.ValidationConfig().squeeze_force


@pytest.mark.parametrize("payload, message", [
    (None, "no such file"),
    ("{not json", "not valid JSON"),
    ({"hand": "salisbury"}, "joint_angles"),
    ({"joint_angles": [[0, 0]], "object": {}}, "shape"),
    ({"joint_angles": np.zeros((3, 3)).tolist()}, "object"),
    ({"joint_angles": np.zeros((3, 3)).tolist(),
      "object": {"type": "box", "size": [1, -1, 1], "position": [0, 0, 2]}}, "object"),
    ({"joint_angles": np.zeros((3, 3)).tolist(), "hand": "nohand",
      "object": {"type": "box", "size": [1, 1, 1], "position": [0, 0, 2]}}, "unknown hand"),
])
def test_cli_bad_input_is_one_line_error(tmp_path, capsys, payload, message):
    path = tmp_path / "r.json"
    if payload is not None:
        path.write_text(payload if isinstance(payload, str) else json.dumps(payload))
    assert main([str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and message in err and "\n" not in err


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_cli_bad_model_kp_is_one_line_error(tmp_path, capsys, value):
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"joint_angles": pinch().tolist(), "object": {
        "size": BOX["size"], "position": BOX["position"]}}))
    assert main([str(path), "--model-kp", value]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "--model-kp" in err and "\n" not in err


@pytest.mark.parametrize("flag, value", [("--squeeze-force", "0"), ("--squeeze-force", "nan"),
                                         ("--squeeze-friction", "-0.5")])
def test_cli_bad_squeeze_setting_is_one_line_error(tmp_path, capsys, flag, value):
    path = _result_json(tmp_path / "r.json", pinch())
    assert main([str(path), "--squeeze", "balanced", flag, value]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and flag[2:].replace("-", "_") in err and "\n" not in err


def test_cli_subprocess_no_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "jaxgrasp.validate", str(tmp_path / "x.json")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "error:" in r.stderr


def test_load_grasp_defaults(tmp_path):
    p = tmp_path / "r.json"
    p.write_text(json.dumps({"joint_angles": pinch().tolist(),
                             "object": {"size": BOX["size"], "position": BOX["position"]}}))
    hand, box, q = load_grasp(p)
    assert hand.lower.shape == (3, 3)
    np.testing.assert_allclose(np.asarray(box.rotation), np.eye(3))


def test_validate_many_pool_matches_serial(hand, box):
    """A pool started for the call and one kept across calls (validation_pool) give the
    serial results."""
    grasps = [(hand, box, pinch()), (hand, box, OPEN)]
    serial = [P.validate_grasp(*g) for g in grasps]
    runs = [P.validate_many(grasps, processes=2)]
    with P.validation_pool(2) as pool:
        runs += [P.validate_many(grasps, pool=pool), P.validate_many(grasps[::-1], pool=pool)[::-1]]
        assert P.validate_many([], pool=pool) == []
    for pooled in runs:
        assert [r.success for r in pooled] == [True, False]
        for a, b in zip(pooled, serial, strict=True):
            for k in P.DIRECTIONS:
                assert a.directions[k].displacement == pytest.approx(b.directions[k].displacement)


def test_physics_pick_takes_the_best_restart_that_holds(hand, box):
    """jaxgrasp.run --pick physics: restarts ranked as the engine ranks them (feasible first,
    then fitness), the first whose grasp holds wins; none holding -> the engine's best."""
    from typing import NamedTuple

    import jax.numpy as jnp

    from jaxgrasp.evolve import GeneticSearch
    from jaxgrasp.search import physics_pick, restart_ranking

    class State(NamedTuple):
        best_fitness: jnp.ndarray
        best_feasible: jnp.ndarray
        best_genome: jnp.ndarray

    search = GeneticSearch(None, hand.lower, hand.upper)
    genomes = jnp.asarray(np.stack([OPEN, pinch(), pinch()]).reshape(3, 9), jnp.float32)
    state = State(jnp.array([5.0, 3.0, 4.0]), jnp.array([True, True, False]), genomes)
    assert restart_ranking(search, state) == [0, 1, 2]
    assert physics_pick(hand, box, search, state, processes=1) == (1, [False, True, True])
    none = state._replace(best_genome=jnp.stack([genomes[0]] * 3))
    assert physics_pick(hand, box, search, none, processes=1) == (0, [False] * 3)
