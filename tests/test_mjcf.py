"""Hands read from MJCF (jaxgrasp.mjcf): loading, kinematics against MuJoCo, couplings,
fingertip choice, bad input, the reach centre, and the fitness of an N-finger hand."""

import dataclasses
import functools
import itertools
import math
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_dir

mujoco = pytest.importorskip("mujoco")

import jaxgrasp  # noqa: E402
from jaxgrasp import mjcf  # noqa: E402
from jaxgrasp.fitness import default_params  # noqa: E402
from jaxgrasp.hands import get_hand, shadow_gym_model_path, shadow_model_path  # noqa: E402
from jaxgrasp.kinematics import apply_couplings, forward_kinematics  # noqa: E402
from jaxgrasp.units import METRES_PER_INCH  # noqa: E402

FK = jax.jit(jax.vmap(forward_kinematics, in_axes=(None, 0)))
SHADOW_SUBSET = ("rh_thdistal", "rh_ffdistal", "rh_mfdistal")

COUPLED_XML = """
<mujoco model="coupled">
  <compiler angle="radian"/>
  <worldbody>
    <body name="arm" pos="0.1 0 0.2" euler="0.2 0.3 0.5">
      <joint name="wrist" axis="0 1 0" range="-0.5 0.5"/>
      <geom type="capsule" fromto="0 0 -0.1 0 0 0" size="0.02"/>
      <body name="palm" pos="0 0 0.05" quat="0.9 0.1 0.2 0.3">
        <geom name="palm_box" type="box" size="0.04 0.03 0.01"/>
        <body name="f1_prox" pos="0.02 0 0.012">
          <joint name="f1_j1" axis="0 1 0" range="-0.5 1.5"/>
          <joint name="f1_yaw" axis="1 0 0.2" pos="0 0 0.005" range="-0.3 0.3"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.008"/>
          <body name="f1_dist" pos="0 0.003 0.04" quat="0.96 0 0.28 0">
            <joint name="f1_j2" axis="0 1 0" range="0 1.2"/>
            <geom name="f1_tip" type="capsule" fromto="0 0 0 0 0 0.03" size="0.007"/>
          </body>
        </body>
        <body name="f2_prox" pos="-0.02 0 0.012" euler="0 0 3.14159265">
          <joint name="f2_j1" axis="0 1 0" range="-0.5 1.5"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.008"/>
          <body name="f2_dist" pos="0 0 0.04">
            <joint name="f2_j2" axis="0 1 0" range="0 1.2"/>
            <geom name="f2_box" type="box" size="0.006 0.007 0.015" pos="0 0 0.015"/>
            <site name="f2_site" pos="0 0 0.03"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <equality>
    <joint joint1="f1_j2" joint2="f1_j1" polycoef="0.1 0.8 0 0 0"/>
  </equality>
</mujoco>
"""


def _coupled_path(tmp_dir) -> str:
    path = os.path.join(tmp_dir, "coupled.xml")
    with open(path, "w") as f:
        f.write(COUPLED_XML)
    return path


def _allegro_path() -> str:
    base = shared_dir()
    path = None if base is None else base / "hands" / "allegro_right" / "right_hand.xml"
    if path is None or not path.exists():
        pytest.skip("the Allegro hand lives in ../shared, absent here (set JAXGRASP_SHARED)")
    return str(path)


@functools.cache
def _tmp() -> str:
    import tempfile

    return tempfile.mkdtemp(prefix="jaxgrasp-mjcf-test-")


def _shadow_tendon_path() -> str:
    """The mjx Shadow hand with a fixed tendon FFJ1 + FFJ2 driven by one actuator (the
    FFJ0 tendon of the full Shadow model)."""
    spec = mujoco.MjSpec.from_file(shadow_model_path())
    spec.meshdir = os.path.join(os.path.dirname(shadow_model_path()), spec.meshdir or "")
    tendon = spec.add_tendon(name="rh_FFJ0")
    tendon.wrap_joint("rh_FFJ1", 1.0)
    tendon.wrap_joint("rh_FFJ2", 1.0)
    spec.add_actuator(name="rh_A_FFJ0", target="rh_FFJ0", trntype=mujoco.mjtTrn.mjTRN_TENDON)
    path = os.path.join(_tmp(), "shadow_tendon.xml")
    with open(path, "w") as f:
        f.write(spec.to_xml())
    return path


def _shadow_gym_path() -> str:
    """gymnasium-robotics' Shadow hand (skips where the package is not installed)."""
    try:
        return shadow_gym_model_path()
    except ValueError:
        pytest.skip("gymnasium-robotics is not installed (pip install 'jaxgrasp[gym]')")


PATHS = {
    "shadow": lambda: (shadow_model_path(), None),
    "allegro": lambda: (_allegro_path(), None),
    "coupled": lambda: (_coupled_path(_tmp()), None),
    "shadow_subset": lambda: (shadow_model_path(), SHADOW_SUBSET),
    "shadow_tendon": lambda: (_shadow_tendon_path(), None),
    "shadow_gym": lambda: (_shadow_gym_path(), None),
}


@functools.cache
def _load_cached(name):
    path, tips = PATHS[name]()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return mjcf.from_mjcf(path, tips), mujoco.MjModel.from_xml_path(path)


def load(name):
    return _load_cached(name)


def _jid(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)


def _tip_body(model, name):
    for obj, attr in ((mujoco.mjtObj.mjOBJ_GEOM, "geom_bodyid"),
                      (mujoco.mjtObj.mjOBJ_SITE, "site_bodyid")):
        i = mujoco.mj_name2id(model, obj, name)
        if i >= 0:
            return int(getattr(model, attr)[i])
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)


def _random_q(hand, n, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(hand.lower, float), np.asarray(hand.upper, float)
    return lo + (hi - lo) * rng.random((n,) + lo.shape)


# ----------------------------------------------------------------------------- loading


@pytest.mark.parametrize("name, f, j", [("shadow", 5, 5), ("allegro", 4, 4), ("coupled", 2, 3),
                                        ("shadow_subset", 3, 5)])
def test_load_shapes_names_ranges(name, f, j):
    hand, model = load(name)
    assert hand.lower.shape == (f, j)
    assert len(hand.info.joint_names) == f and all(len(n) == j for n in hand.info.joint_names)
    assert os.path.isabs(hand.info.model_path) and hand.info.model_unit == 1.0
    coupled = {(c.finger, c.joint) for c in hand.info.couplings}
    sources = {(c.finger, c.source) for c in hand.info.couplings}
    for fi, names in enumerate(hand.info.joint_names):
        for ji, n in enumerate(names):
            lo, hi = float(hand.lower[fi, ji]), float(hand.upper[fi, ji])
            if n is None or (fi, ji) in coupled:
                assert lo == hi == 0.0
                continue
            jid = _jid(model, n)
            assert jid >= 0 and model.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE
            mlo, mhi = model.jnt_range[jid]
            if (fi, ji) in sources:
                assert mlo - 1e-6 <= lo <= hi <= mhi + 1e-6
            else:
                np.testing.assert_allclose([lo, hi], [mlo, mhi], atol=1e-6)
    assert np.all(np.asarray(hand.fingertip_radius) > 0)
    assert np.all(np.asarray(hand.link_radius) <= np.asarray(hand.fingertip_radius)[:, None]
                  + 1e6 * (np.arange(j) < j - 1))


def test_shadow_details():
    hand, _ = load("shadow")
    assert hand.info.root_body == "rh_palm"
    assert [n for n, _ in hand.info.fixed_joints] == ["rh_WRJ2", "rh_WRJ1"]
    assert hand.roles.thumb == 4 and hand.roles.fingers == (0, 1, 2, 3)
    assert hand.info.joint_names[0] == (None, "rh_FFJ4", "rh_FFJ3", "rh_FFJ2", "rh_FFJ1")
    assert hand.info.couplings == ()  # the mjx model's tendons are commented out
    assert hand.palm_planes.shape[0] >= 1 and hand.palm_planes.shape[2] == 4
    # the contact exclude thproximal-thmiddle: links 1 and 3 of the thumb
    assert (4 * 5 + 1, 4 * 5 + 3) in hand.info.excluded_links


def test_shadow_registry_and_warning():
    with pytest.warns(UserWarning, match="rh_WRJ2, rh_WRJ1"):
        hand = get_hand("shadow")
    assert hand.info.name == "shadow" and hand.num_fingers == 5
    with pytest.warns(UserWarning, match="rh_WRJ2, rh_WRJ1"):  # read once, said every time
        assert get_hand("shadow") is hand
    with pytest.raises(ValueError, match="MJCF"):
        get_hand("salisbury", fingertips=["a", "b"])
    try:
        gym = get_hand("shadow-gym")
    except ValueError as e:
        assert "gymnasium-robotics" in str(e)
        pytest.skip("gymnasium-robotics is not installed")
    # gymnasium-robotics' Shadow hand: five fingers, the distal joints coupled by its tendons
    assert gym.info.name == "shadow-gym" and gym.num_fingers == 5
    assert len(gym.info.couplings) == 4 and dict(gym.info.fixed_joints).keys() == {
        "robot0:WRJ1", "robot0:WRJ0"}


def test_loads_are_cached_per_unchanged_file(tmp_path):
    """A second load of one unchanged file with the same arguments returns the same hand and
    repeats the load's warnings; other arguments or a changed file (new size or time) load
    again."""
    def load_warned(*args, **kw):
        with warnings.catch_warnings(record=True) as said:
            warnings.simplefilter("always")
            hand = mjcf.from_mjcf(*args, **kw)
        return hand, [str(w.message) for w in said]

    shadow, said = load_warned(shadow_model_path())
    again, said_again = load_warned(shadow_model_path())
    assert again is shadow and said_again == said and any("held fixed" in m for m in said)
    path = tmp_path / "coupled.xml"
    path.write_text(COUPLED_XML)
    a, _ = load_warned(path)
    assert load_warned(path)[0] is a
    assert load_warned(path, name="other")[0].info.name == "other"
    stat = os.stat(path)
    path.write_text(COUPLED_XML.replace('model="coupled"', 'model="changed"'))
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    b, _ = load_warned(path)
    assert b is not a
    np.testing.assert_array_equal(np.asarray(b.lower), np.asarray(a.lower))


# ----------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("name", ["shadow", "allegro", "coupled", "shadow_subset",
                                  "shadow_tendon", "shadow_gym"])
def test_fk_against_mujoco(name):
    hand, model = load(name)
    data = mujoco.MjData(model)
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, hand.info.root_body)
    qs = _random_q(hand, 20, seed=1)
    kin = jax.tree.map(np.asarray, FK(hand, jnp.asarray(np.concatenate(
        [np.zeros((1,) + hand.lower.shape), qs]), jnp.float32)))
    size = np.ptp(kin.fingertips.reshape(-1, 3), axis=0).max()
    scale = 1.0 / METRES_PER_INCH

    def pose(q):
        data.qpos[:] = mjcf.qpos_of(model, hand, q)
        mujoco.mj_kinematics(model, data)
        return data.xpos[root].copy(), data.xmat[root].reshape(3, 3).copy()

    # the fingertip point in its body's frame, from the zero pose
    p0, r0 = pose(np.zeros(hand.lower.shape))
    bodies = [_tip_body(model, n) for n in hand.info.fingertip_names]
    local = []
    for f, b in enumerate(bodies):
        world = p0 + r0 @ kin.fingertips[0, f] / scale
        local.append(data.xmat[b].reshape(3, 3).T @ (world - data.xpos[b]))
    for i, q in enumerate(qs):
        p, r = pose(q)
        np.testing.assert_allclose(p, p0, atol=1e-12)  # the root does not move
        hand_frame = lambda x, p=p, r=r: (r.T @ (x - p)) * scale  # noqa: E731
        for f, names in enumerate(hand.info.joint_names):
            b = bodies[f]
            tip = hand_frame(data.xpos[b] + data.xmat[b].reshape(3, 3) @ local[f])
            np.testing.assert_allclose(kin.fingertips[i + 1, f], tip, atol=1e-5 * size)
            for j, n in enumerate(names):
                if n is not None:
                    np.testing.assert_allclose(kin.joint_positions[i + 1, f, j],
                                               hand_frame(data.xanchor[_jid(model, n)]),
                                               atol=1e-5 * size)


def test_fk_jit_vmap_matches_plain():
    hand, _ = load("shadow")
    qs = jnp.asarray(_random_q(hand, 3, seed=2), jnp.float32)
    batched = FK(hand, qs)
    for i in range(3):
        plain = forward_kinematics(hand, qs[i])
        np.testing.assert_allclose(batched.fingertips[i], plain.fingertips, atol=1e-5)
        np.testing.assert_allclose(batched.joint_positions[i], plain.joint_positions,
                                   atol=1e-5)


# ----------------------------------------------------------------------------- couplings


def test_joint_equality_coupling():
    hand, model = load("coupled")
    (c,) = hand.info.couplings
    names = hand.info.joint_names
    assert names[c.finger][c.joint] == "f1_j2" and names[c.finger][c.source] == "f1_j1"
    assert math.isclose(c.scale, 0.8) and math.isclose(c.offset, 0.1)
    # the source's range shrinks so that f1_j2 = 0.1 + 0.8 q stays in [0, 1.2]
    np.testing.assert_allclose([hand.lower[c.finger, c.source], hand.upper[c.finger, c.source]],
                               [-0.125, 1.375], atol=1e-6)
    q = np.zeros(hand.lower.shape)
    q[c.finger, c.source] = 0.5
    mapping = mjcf.joint_mapping(hand, q)
    assert math.isclose(mapping["f1_j2"], 0.5, rel_tol=1e-6)
    assert mapping["wrist"] == 0.0 and set(mapping) == {
        "wrist", "f1_j1", "f1_yaw", "f1_j2", "f2_j1", "f2_j2"}
    np.testing.assert_allclose(mjcf.joint_angles(hand, q)[c.finger, c.joint], 0.5, atol=1e-6)
    assert hand.info.root_body == "palm" and hand.info.fixed_joints == (("wrist", 0.0),)


def test_tendon_coupling_shadow_variant():
    hand, _ = load("shadow_tendon")
    (c,) = hand.info.couplings
    names = hand.info.joint_names[c.finger]
    assert (names[c.joint], names[c.source]) == ("rh_FFJ1", "rh_FFJ2")
    assert (c.scale, c.offset) == (1.0, 0.0)  # equal split of the tendon length


# ----------------------------------------------------------------------------- fingertips


def test_fingertips_by_geom_site_body():
    path = _coupled_path(_tmp())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        by_geom = mjcf.from_mjcf(path, ["f1_tip", "f2_box"])
        by_site = mjcf.from_mjcf(path, ["f1_dist", "f2_site"])
    kin_g = forward_kinematics(by_geom, jnp.zeros(by_geom.lower.shape))
    kin_s = forward_kinematics(by_site, jnp.zeros(by_site.lower.shape))
    # f1: capsule end cap (geom) = the body's rule (its only geom)
    np.testing.assert_allclose(kin_g.fingertips[0], kin_s.fingertips[0], atol=1e-6)
    np.testing.assert_allclose(by_geom.fingertip_radius[0], 0.007 / METRES_PER_INCH, rtol=1e-6)
    # f2: the site at the box's end face; the box's inscribed sphere sits r inside the face
    r = float(by_geom.fingertip_radius[1])
    np.testing.assert_allclose(r, 0.006 / METRES_PER_INCH, rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(kin_s.fingertips[1] - kin_g.fingertips[1]), r,
                               rtol=1e-5)
    assert by_site.info.fingertip_names == ("f1_dist", "f2_site")


def test_shadow_subset_keeps_three_fingers():
    hand, _ = load("shadow_subset")
    full, _ = load("shadow")
    assert hand.info.fingertip_names == SHADOW_SUBSET and hand.roles.thumb == 0
    fixed = dict(hand.info.fixed_joints)
    assert "rh_RFJ3" in fixed and "rh_LFJ5" in fixed and "rh_FFJ3" not in fixed
    assert fixed["rh_RFJ3"] == 0.0
    kin = forward_kinematics(hand, jnp.zeros(hand.lower.shape))
    kin_full = forward_kinematics(full, jnp.zeros(full.lower.shape))
    np.testing.assert_allclose(kin.fingertips, kin_full.fingertips[np.array([4, 0, 1])], atol=1e-5)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("case, match", [
    ("missing", "no MJCF file"),
    ("malformed", "malformed MJCF"),
    ("no_hinge", "no hinge joints"),
    ("unknown_tip", "'nope' is no geom, site or body"),
    ("one_tip", "at least two fingertips"),
    ("bad_mesh", "mesh"),
])
def test_bad_input(case, match, tmp_path):
    texts = {
        "malformed": "<mujoco><worldbody><body></mujoco>",
        "no_hinge": "<mujoco><worldbody><body><joint type='slide'/><geom size='.1'/></body>"
                    "</worldbody></mujoco>",
        "bad_mesh": "<mujoco><asset><mesh name='m' file='absent.stl'/></asset><worldbody>"
                    "<body><joint/><geom type='mesh' mesh='m'/></body></worldbody></mujoco>",
    }
    path = str(tmp_path / f"{case}.xml")
    tips = None
    if case in texts:
        with open(path, "w") as f:
            f.write(texts[case])
    elif case != "missing":
        path = _coupled_path(str(tmp_path))
        tips = ["f1_tip", "nope"] if case == "unknown_tip" else ["f1_tip"]
    with pytest.raises(ValueError, match=match) as e:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mjcf.from_mjcf(path, tips)
    assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------- reach centre


@pytest.mark.parametrize("name", ["shadow", "allegro"])
def test_reach_center(name):
    hand, _ = load(name)
    c = mjcf.reach_center(hand, num=1024)
    assert c.shape == (3,) and np.all(np.isfinite(c))
    planes = np.asarray(hand.palm_planes, float)
    clear = (planes[..., :3] @ c - planes[..., 3]).max(-1)
    assert np.all(clear > 0)  # outside every palm solid
    q = _random_q(hand, 256, seed=3)
    tips = np.asarray(FK(hand, jnp.asarray(q, jnp.float32)).fingertips).reshape(-1, 3)
    size = np.ptp(tips, axis=0).max()
    assert np.linalg.norm(tips - c, axis=1).min() < 0.25 * size  # within reach


# ----------------------------------------------------------------------------- fitness


def _problem(name):
    hand, _ = load(name)
    c = mjcf.reach_center(hand, num=1024)
    box = jaxgrasp.Box(size=(1.0, 1.0, 1.0), position=tuple(float(x) for x in c))
    params = default_params(hand)
    assert np.shape(params.sphere_radius) == (hand.num_fingers,)
    return jaxgrasp.GraspProblem(hand=hand, obj=box, params=params), box


@pytest.mark.parametrize("name", [pytest.param("shadow", marks=pytest.mark.slow), "allegro"])
def test_fitness_finite(name):
    problem, box = _problem(name)
    for q in _random_q(problem.hand, 2, seed=4):  # eager: no compile of the whole fitness
        value, feasible = problem.fitness(jnp.asarray(q, jnp.float32), box)
        assert np.isfinite(float(value)) and feasible.dtype == jnp.bool_


@pytest.mark.parametrize("name", ["allegro", pytest.param("shadow", marks=pytest.mark.slow)])
def test_fitness_jit_vmap_matches_plain(name):
    problem, box = _problem(name)
    qs = jnp.asarray(_random_q(problem.hand, 2, seed=5), jnp.float32)
    values, feasible = jax.jit(jax.vmap(lambda q: problem.fitness(q, box)))(qs)
    for i in range(len(qs)):
        value, ok = problem.fitness(qs[i], box)
        np.testing.assert_allclose(float(values[i]), float(value), rtol=1e-4, atol=1e-4)
        assert bool(feasible[i]) == bool(ok)


def test_tiny_search_runs():
    problem, _ = _problem("allegro")
    search = problem.search(population_size=16, generations=10)
    result = search.run(jax.random.key(0), 10)
    assert np.all(np.isfinite(np.asarray(result.best_genome)))
    value, _ = problem.fitness(jnp.asarray(result.best_genome))
    assert np.isfinite(float(value))


@pytest.mark.parametrize("name", ["shadow", "allegro"])
def test_rules_for_many_fingers(name):
    from jaxgrasp import fitness as fit
    from jaxgrasp import rules

    hand, _ = load(name)
    f, j = hand.lower.shape
    seg, tip_seg, tip_tip = rules.collision_pairs(f, j, rules.static_link_lengths(hand),
                                                  frozenset(hand.info.excluded_links))
    assert len(tip_tip) == f * (f - 1) // 2 and seg and tip_seg
    assert not set(seg) & set(hand.info.excluded_links)
    box = jaxgrasp.Box(size=(0.5, 0.5, 0.5), position=(0.0, 0.0, -30.0))
    params = default_params(hand)
    open_q = jnp.clip(jnp.zeros(hand.lower.shape), hand.lower, hand.upper)
    ctx = fit.make_context(hand, open_q, box, params)
    assert bool(rules.rule_link_collision(ctx)) and bool(rules.rule_fingertip_separation(ctx))
    assert bool(rules.rule_palm(ctx))
    # some random poses collide (a 4- or 5-finger hand's fingers cross), not all
    qs = jnp.asarray(_random_q(hand, 16, seed=6), jnp.float32)
    ok = jax.jit(jax.vmap(lambda q: rules.rule_link_collision(
        fit.make_context(hand, q, box, params))))(qs)
    assert 0 < int(np.sum(ok)) < len(qs)


def _box_links(hand, model):
    """``(f, j, geom)`` of every box collision geom on the body of a link's joint."""
    out = []
    for f, names in enumerate(hand.info.joint_names):
        for j, n in enumerate(names):
            if n is None:
                continue
            body = model.jnt_bodyid[_jid(model, n)]
            out += [(f, j, g) for g in range(model.ngeom) if model.geom_bodyid[g] == body
                    and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
                    and (model.geom_contype[g] or model.geom_conaffinity[g])]
    return out


def test_link_sides_fill_out_the_link_boxes():
    """The Allegro's link boxes against their capsules (the link's axis capsule and side
    capsules, posed by forward_kinematics) at random poses, from MuJoCo's geom poses: the
    side capsules lie inside the box's cross-section, both wide side faces' centres are on a
    side capsule's surface, and every long edge lies at most ``rho (sqrt 2 - 1)`` outside
    them; the box they stand for (``box_section``) has the box's corners."""
    from jaxgrasp.hands import box_section, face_sides

    hand, model = load("allegro")
    data = mujoco.MjData(model)
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, hand.info.root_body)
    scale = 1.0 / METRES_PER_INCH
    sides = np.asarray(hand.link_sides, float)
    side_r = np.asarray(hand.link_side_radius, float)
    radius = np.asarray(hand.link_radius, float)
    boxes = _box_links(hand, model)
    assert len(boxes) == 16
    tol = 1e-4 * scale
    for q in _random_q(hand, 4, seed=3):
        kin = jax.tree.map(np.asarray, forward_kinematics(hand, jnp.asarray(q, jnp.float32)))
        data.qpos[:] = mjcf.qpos_of(model, hand, q)
        mujoco.mj_kinematics(model, data)
        p, r = data.xpos[root], data.xmat[root].reshape(3, 3)
        for f, j, g in boxes:
            rot = r.T @ data.geom_xmat[g].reshape(3, 3)
            centre = r.T @ (data.geom_xpos[g] - p) * scale
            half = model.geom_size[g] * scale
            caps = [(kin.segment_starts[f, j], kin.segment_ends[f, j], radius[f, j])] + [
                tuple(kin.joint_positions[f, j] + kin.link_rotations[f, j] @ v
                      for v in sides[f, j, i]) + (side_r[f, j, i],)
                for i in range(sides.shape[2]) if np.any(sides[f, j, i])]
            k = int(np.argmax(np.abs(rot.T @ (kin.segment_ends[f, j]
                                               - kin.segment_starts[f, j]))))
            narrow, wide = sorted((i for i in range(3) if i != k), key=lambda i: half[i])

            def outside(x, caps=caps):  # signed distance of x to the capsules' union
                return min(_point_segment(x, a, b) - rs for a, b, rs in caps)

            for a, b, rs in caps[1:]:
                for e in (a, b):
                    local = rot.T @ (e - centre)
                    assert abs(local[narrow]) + rs <= half[narrow] + tol
                    assert abs(local[wide]) + rs <= half[wide] + tol
            for sign in (1.0, -1.0):  # a side capsule's surface passes through it
                face = centre + sign * half[wide] * rot[:, wide]
                assert min(abs(_point_segment(face, a, b) - rs) for a, b, rs in caps[1:]) < tol
            rho = 0.25 * half[narrow]
            for s1 in (1.0, -1.0):
                for s2 in (1.0, -1.0):
                    edge = centre + s1 * half[narrow] * rot[:, narrow] \
                        + s2 * half[wide] * rot[:, wide]
                    assert outside(edge) <= rho * (math.sqrt(2) - 1) + tol
            used = face_sides(sides, side_r, radius)[f, j]
            a, b, u, v = (kin.link_rotations[f, j] @ x for x in box_section(
                sides[f, j], side_r[f, j], used))
            ours = [kin.joint_positions[f, j] + e + s1 * u + s2 * v for e in (a, b)
                    for s1 in (1, -1) for s2 in (1, -1)]
            for signs in itertools.product((1.0, -1.0), repeat=3):
                corner = centre + rot @ (np.array(signs) * half)
                assert min(np.linalg.norm(corner - x) for x in ours) < tol


def _point_segment(x, a, b):
    t = np.clip(np.dot(x - a, b - a) / max(np.dot(b - a, b - a), 1e-30), 0.0, 1.0)
    return float(np.linalg.norm(x - (a + t * (b - a))))


def test_link_penetration_sees_a_box_links_side_face():
    """A slab pressed into the side face of the Allegro middle finger's medial link box:
    MuJoCo's distance between the two boxes is the pressed depth, and the link-penetration
    rule rejects 2 mm (over its 1/32 in allowance) and accepts a 0.5 mm gap, though the
    link's capsule (radius = the box's smaller half-extent) reaches neither."""
    from jaxgrasp import fitness as fit
    from jaxgrasp import rules

    hand, model = load("allegro")
    data = mujoco.MjData(model)
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, hand.info.root_body)
    scale = 1.0 / METRES_PER_INCH
    f = hand.info.fingertip_names.index("mf_distal")
    (g,) = [g for ff, j, g in _box_links(hand, model) if ff == f and j == 2]
    q = np.clip(np.full(hand.lower.shape, 0.3), hand.lower, hand.upper)
    data.qpos[:] = mjcf.qpos_of(model, hand, q)
    mujoco.mj_kinematics(model, data)
    p, r = data.xpos[root], data.xmat[root].reshape(3, 3)
    rot = r.T @ data.geom_xmat[g].reshape(3, 3)
    centre = r.T @ (data.geom_xpos[g] - p)
    half = model.geom_size[g]
    wide = int(np.argmax(half[:2]))  # the box's length is its z
    slab = np.array([half[0], half[1], half[2]]) * 0.5
    slab[wide] = 0.002
    params = default_params(hand)
    for depth, ok in ((0.002, False), (-0.0005, True)):
        pos = centre + (half[wide] + slab[wide] - depth) * rot[:, wide]
        spec = mujoco.MjSpec()
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=slab,
                                pos=pos, quat=_quat_of(rot))
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=half,
                                pos=centre, quat=_quat_of(rot))
        m2 = spec.compile()
        d2 = mujoco.MjData(m2)
        mujoco.mj_forward(m2, d2)
        dist = mujoco.mj_geomDistance(m2, d2, 0, 1, 0.01, None)
        np.testing.assert_allclose(dist, -depth, atol=1e-6)
        box = jaxgrasp.Box(size=2 * slab * scale, position=pos * scale, rotation=rot)
        ctx = fit.make_context(hand, jnp.asarray(q, jnp.float32), box, params)
        assert bool(rules.rule_link_penetration(ctx)) is ok, depth
        no_sides = fit.make_context(hand._replace(link_sides=None),
                                    jnp.asarray(q, jnp.float32), box, params)
        assert bool(rules.rule_link_penetration(no_sides))


def test_link_collision_sees_box_links_side_by_side():
    """The Allegro's first and middle fingers' distal link boxes overlap side by side (MuJoCo:
    more than 4 mm deep) where their axis capsules (radius = the boxes' smaller half-extent)
    stay apart: the self-collision rule, checking each box link as the hull of its two face
    capsules, rejects the grasp; the axis capsules alone accept it."""
    from jaxgrasp import fitness as fit
    from jaxgrasp import rules

    hand, model = load("allegro")
    q = np.array([[-0.155, 0.096, 1.307, 0.115], [0.4, 0.114, 1.321, 1.433],
                  [0.377, -0.017, -0.167, 0.46], [0.845, 0.891, 0.381, 1.704]])
    data = mujoco.MjData(model)
    data.qpos[:] = mjcf.qpos_of(model, hand, q)
    mujoco.mj_kinematics(model, data)
    boxes = {(f, j): g for f, j, g in _box_links(hand, model)}
    depth = -mujoco.mj_geomDistance(model, data, boxes[(0, 3)], boxes[(1, 3)], 0.02, None)
    assert depth > 0.004
    far = jaxgrasp.Box(size=(0.1, 0.1, 0.1), position=(0.0, 0.0, -20.0))  # no object near
    params = default_params(hand)
    g = jnp.asarray(q, jnp.float32)
    assert not bool(rules.rule_link_collision(fit.make_context(hand, g, far, params)))
    axes_only = hand._replace(link_sides=None)
    assert bool(rules.rule_link_collision(fit.make_context(axes_only, g, far, params)))
    # the open hand: no box overlaps, and the rule agrees
    q0 = jnp.asarray(np.clip(np.zeros(hand.lower.shape), hand.lower, hand.upper), jnp.float32)
    assert bool(rules.rule_link_collision(fit.make_context(hand, q0, far, params)))


def _quat_of(rot):
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot).ravel())
    return quat


def test_root_override():
    path = _coupled_path(_tmp())
    with pytest.warns(UserWarning, match="wrist"):
        hand = mjcf.from_mjcf(path, root="arm")  # the wrist is on the root body: held
    default, _ = load("coupled")
    assert hand.info.root_body == "arm" and hand.info.joint_names == default.info.joint_names
    # the same fingers, in the arm's frame: the same distances between fingertips
    q = jnp.asarray(_random_q(default, 1, seed=7)[0], jnp.float32)
    tips, tips0 = forward_kinematics(hand, q).fingertips, forward_kinematics(default, q).fingertips
    np.testing.assert_allclose(np.linalg.norm(tips[0] - tips[1]),
                               np.linalg.norm(tips0[0] - tips0[1]), rtol=1e-5)
    with pytest.raises(ValueError, match="at least two fingertips"):
        mjcf.from_mjcf(path, root="f1_prox")


# ----------------------------------------------------------------------------- unreachable pairs
def _pair_distances(hand, q, pairs):
    """``[N, P]`` distances (float64, from the JAX kinematics) of the ``(kind, i, k)`` pairs of
    :func:`jaxgrasp.reach.unreachable_pairs` for genomes ``q [N, F, J]``, and their radii sums."""
    from jaxgrasp.hands import fingertip_radii, link_radii

    j = hand.lower.shape[1]
    kin = FK(hand, jnp.asarray(q, jnp.float32))
    s, e, t = (np.asarray(x, np.float64) for x in (kin.segment_starts, kin.segment_ends,
                                                  kin.fingertips))
    lr, rt = np.asarray(link_radii(hand), np.float64), np.asarray(fingertip_radii(hand))
    out, need = [], []
    for kind, a, b in pairs:
        (fb, jb) = divmod(b, j) if kind != "tip_tip" else (b, None)
        if kind == "link":
            fa, ja = divmod(a, j)
            d = np.sqrt(np.asarray(jaxgrasp.geometry.segment_distance2(
                s[:, fa, ja], e[:, fa, ja], s[:, fb, jb], e[:, fb, jb])))
            need.append(lr[fa, ja] + lr[fb, jb])
        elif kind == "tip_link":
            d = np.sqrt(np.asarray(jaxgrasp.geometry.point_segment_distance2(
                t[:, a], s[:, fb, jb], e[:, fb, jb])))
            need.append(rt[a] + lr[fb, jb])
        else:
            d = np.linalg.norm(t[:, a] - t[:, b], axis=-1)
            need.append(rt[a] + rt[b])
        out.append(d)
    return np.stack(out, axis=1), np.array(need)


def _box_genomes(hand, n, seed):
    """``n`` genomes in the joint box: uniform, and as many with each entry at its lower
    limit, its upper limit or uniform (one in three each: the box's faces and corners)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(hand.lower, float), np.asarray(hand.upper, float)
    uniform = lo + (hi - lo) * rng.random((n,) + lo.shape)
    pick = rng.integers(0, 3, (n,) + lo.shape)
    faces = np.where(pick == 0, lo, np.where(pick == 1, hi, uniform[::-1]))
    return np.concatenate([uniform, faces])


@pytest.mark.parametrize("name", ["shadow", "allegro", "coupled", "shadow_tendon"])
def test_unreachable_pairs_never_meet(name):
    """Every pair :func:`jaxgrasp.reach.unreachable_pairs` drops stays apart (beyond its radii
    sum) on a dense sampling of the joint box, faces and corners included, in the JAX
    kinematics; the NumPy chain of the bound is that kinematics."""
    from jaxgrasp import reach

    hand, _ = load(name)
    pairs = hand.info.unreachable_pairs
    q = _box_genomes(hand, 20000, seed=11)
    kin = FK(hand, jnp.asarray(q[:64], jnp.float32))
    a = reach._arrays(hand)
    for f in range(hand.num_fingers):
        theta = np.asarray(jax.vmap(lambda g: apply_couplings(hand, g))(
            jnp.asarray(q[:64], jnp.float32)))[:, f]
        pts = reach.chain_points(a, f, theta.astype(np.float64))
        np.testing.assert_allclose(pts[:, :-1], kin.joint_positions[:, f], atol=1e-4)
        np.testing.assert_allclose(pts[:, -1], kin.fingertips[:, f], atol=1e-4)
    if not pairs:
        return
    d, need = _pair_distances(hand, q, pairs)
    gap = d.min(axis=0) - need
    assert np.all(gap > 0), [p for p, g in zip(pairs, gap, strict=True) if g <= 0]


@pytest.mark.parametrize("name", ["shadow", "allegro", "shadow_tendon"])
def test_unreachable_pairs_keep_the_verdict(name, monkeypatch):
    """The self-collision rule without the unreachable pairs and the covered fingertips' pairs
    gives the verdict of the rule with every pair, genome by genome (but where that one's
    test of a box link is cautious about a pair proven apart): random genomes (many of which
    collide), and for every dropped pair the genomes of a dense sampling that bring it
    closest."""
    from jaxgrasp import fitness as fit
    from jaxgrasp import rules

    hand, _ = load(name)
    full = hand._replace(info=dataclasses.replace(hand.info, unreachable_pairs=()))
    f, j = hand.lower.shape
    every_pair = rules.collision_pairs(f, j, rules.static_link_lengths(hand),
                                       frozenset(hand.info.excluded_links))
    kept = rules.collision_pairs(f, j, rules.static_link_lengths(hand),
                                 frozenset(hand.info.excluded_links),
                                 frozenset(hand.info.unreachable_pairs), rules.covered_tips(hand))
    dropped = [(kind, *p) for kind, a, b in zip(("link", "tip_link", "tip_tip"), every_pair,
                                                 kept, strict=True)
               for p in sorted(set(a) - set(b))]
    assert hand.info.unreachable_pairs and rules.covered_tips(hand)
    dense = _box_genomes(hand, 20000, seed=12)
    d, _ = _pair_distances(hand, dense, dropped)
    closest = dense[np.argsort(d, axis=0)[:20].ravel()]
    q = np.concatenate([_random_q(hand, 4000, seed=13), closest])
    box = jaxgrasp.Box(size=(0.5, 0.5, 0.5), position=(0.0, 0.0, -30.0))
    params = default_params(hand)

    def verdicts(h):
        return np.asarray(jax.jit(jax.vmap(lambda g: rules.rule_link_collision(
            fit.make_context(h, g, box, params))))(jnp.asarray(q, jnp.float32)))

    pruned = verdicts(hand)
    monkeypatch.setattr(rules, "covered_tips", lambda h: ())
    every = verdicts(full)
    assert 0.05 < every.mean() < 0.95  # both verdicts occur
    assert not np.any(every & ~pruned)  # nothing the rule with every pair accepts is rejected
    # and the dropped pairs never decide a verdict, but for the few genomes where a box
    # link's separating direction (the closest direction of the centre segments) is not the
    # best one and the rule with every pair rejects a pair that is proven apart
    assert np.mean(pruned & ~every) < 1e-3, int(np.sum(pruned & ~every))


def test_unreachable_pairs_shadow_count():
    """The Shadow hand's self-collision rule checks fewer pairs; the Salisbury hand (built in
    code) keeps all of its pairs."""
    from jaxgrasp import rules
    from jaxgrasp.hands import salisbury_hand

    hand, _ = load("shadow")
    f, j = hand.lower.shape
    args = (f, j, rules.static_link_lengths(hand), frozenset(hand.info.excluded_links))
    before = [len(p) for p in rules.collision_pairs(*args)]
    after = [len(p) for p in rules.collision_pairs(*args,
                                                   frozenset(hand.info.unreachable_pairs))]
    covered = [len(p) for p in rules.collision_pairs(*args,
                                                     frozenset(hand.info.unreachable_pairs),
                                                     rules.covered_tips(hand))]
    assert before == [109, 64, 10]  # 183 pairs
    assert after[0] == 90  # 19 link pairs never meet (the box link bounded by its corners)
    # every fingertip sphere lies in its distal capsule: the link pairs imply the tip pairs
    assert rules.covered_tips(hand) == (0, 1, 2, 3, 4)
    assert covered == [90, 0, 0]
    sal = salisbury_hand()
    assert sal.info.unreachable_pairs == ()
    assert [len(p) for p in rules.collision_pairs(3, 3, rules.static_link_lengths(sal))] == [
        12, 12, 3]
