"""Hands as data and forward kinematics, against a float64 4x4 homogeneous-matrix reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import fk_reference, random_rotations

from jaxgrasp.hands import HANDS, Hand, get_hand, make_hand, salisbury_hand
from jaxgrasp.kinematics import axis_angle_matrix, forward_kinematics

FK = jax.jit(jax.vmap(forward_kinematics, in_axes=(None, 0)))
FK1 = jax.jit(forward_kinematics)


def _ref(hand: Hand, q):
    h = jax.tree.map(np.asarray, hand)
    return fk_reference(h.base_positions, h.base_rotations, h.joint_axes, h.joint_offsets,
                        h.tip_offset, np.asarray(q, float))


def test_salisbury_defaults():
    hand = salisbury_hand()
    assert isinstance(hand, Hand)
    assert hand.num_fingers == 3 and hand.num_joints == 3
    np.testing.assert_allclose(hand.base_positions, [[-1, 0.75, 0], [-1, -0.75, 0], [1, 0, 0]])
    np.testing.assert_allclose(hand.lower[0], np.deg2rad([-90, -90, 0]), atol=1e-6)
    np.testing.assert_allclose(hand.upper[0], np.deg2rad([90, 90, 135]), atol=1e-6)
    assert float(hand.fingertip_radius) == 0.375 and np.isclose(float(hand.link_radius), 0.3)
    np.testing.assert_allclose(hand.tip_offset[:, 2], 1.414, atol=1e-6)
    np.testing.assert_allclose(hand.joint_offsets[:, 2, 2], 2.0)
    # yaw axis perpendicular to the two parallel flexion axes
    ax = np.asarray(hand.joint_axes)
    np.testing.assert_allclose(np.einsum("fi,fi->f", ax[:, 0], ax[:, 1]), 0, atol=1e-7)
    np.testing.assert_allclose(np.cross(ax[:, 1], ax[:, 2]), 0, atol=1e-7)
    assert hand.base_positions.dtype == jnp.float32


def test_get_hand():
    assert "salisbury" in HANDS
    assert get_hand("salisbury").num_fingers == 3
    with pytest.raises(ValueError, match="salisbury"):
        get_hand("nope")


@pytest.mark.parametrize("bad", [
    dict(lower=[[0.0, 1.0]], upper=[[0.0, 0.0]]),                   # lower > upper
    dict(joint_axes=[[[0, 0, 0], [0, 1, 0]]]),                       # zero axis
    dict(base_rotations=[2 * np.eye(3)]),                            # not orthonormal
    dict(tip_offset=[[0, 0]]),                                       # bad shape
    dict(link_radius=-1.0),
    dict(base_positions=[[np.nan, 0, 0]]),
])
def test_make_hand_validation(bad):
    kw = dict(base_positions=[[0, 0, 0]], base_rotations=[np.eye(3)],
              joint_axes=[[[0, 0, 1], [0, 1, 0]]], joint_offsets=[[[0, 0, 0], [0, 0, 1]]],
              tip_offset=[[0, 0, 1]], lower=[[-1, -1]], upper=[[1, 1]], link_radius=0.1,
              fingertip_radius=0.1)
    kw.update(bad)
    with pytest.raises(ValueError):
        make_hand(**kw)


@pytest.mark.parametrize("q, finger, tip", [
    (np.zeros((3, 3)), 0, [-1, 0.75, 3.414]),
    (np.zeros((3, 3)), 2, [1, 0, 3.414]),
    (np.array([[0, np.pi / 2, 0]] * 3), 0, [-1 + 3.414, 0.75, 0]),     # flex towards +x
    (np.array([[0, np.pi / 2, 0]] * 3), 2, [1 - 3.414, 0, 0]),         # thumb towards -x
    (np.array([[np.pi / 2, np.pi / 2, 0]] * 3), 0, [-1, 0.75 + 3.414, 0]),  # yaw turns it to +y
    (np.array([[0, 0, np.pi / 2]] * 3), 1, [-1 + 1.414, -0.75, 2.0]),  # distal only
])
def test_hand_worked_poses(q, finger, tip):
    kin = FK1(salisbury_hand(), jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(kin.fingertips[finger], tip, atol=1e-5)


def test_salisbury_against_reference():
    hand = salisbury_hand()
    rng = np.random.default_rng(0)
    q = rng.uniform(np.asarray(hand.lower), np.asarray(hand.upper), (64, 3, 3))
    kin = FK(hand, jnp.asarray(q, jnp.float32))
    for i in range(q.shape[0]):
        joints, tips = _ref(hand, q[i])
        np.testing.assert_allclose(kin.joint_positions[i], joints, atol=2e-5)
        np.testing.assert_allclose(kin.fingertips[i], tips, atol=2e-5)
        d = (tips - joints[:, -1]) / np.linalg.norm(tips - joints[:, -1], axis=-1)[:, None]
        np.testing.assert_allclose(kin.distal_directions[i], d, atol=2e-5)
    # segments: joint j -> joint j+1, the last one to the tip; proximal length preserved
    np.testing.assert_allclose(kin.segment_starts, kin.joint_positions)
    np.testing.assert_allclose(kin.segment_ends[:, :, :-1], kin.joint_positions[:, :, 1:])
    np.testing.assert_allclose(kin.segment_ends[:, :, -1], kin.fingertips)
    lengths = np.linalg.norm(kin.segment_ends - kin.segment_starts, axis=-1)
    np.testing.assert_allclose(lengths[:, :, 1], 2.0, atol=1e-5)
    np.testing.assert_allclose(lengths[:, :, 2], 1.414, atol=1e-5)


def test_general_hand_against_reference():
    """4 fingers x 5 joints with random axes, offsets and base poses."""
    rng = np.random.default_rng(1)
    f, j = 4, 5
    hand = make_hand(
        base_positions=rng.normal(size=(f, 3)), base_rotations=random_rotations(f, 2),
        joint_axes=rng.normal(size=(f, j, 3)), joint_offsets=rng.normal(size=(f, j, 3)),
        tip_offset=rng.normal(size=(f, 3)), lower=-np.ones((f, j)) * 2, upper=np.ones((f, j)) * 2,
        link_radius=0.2, fingertip_radius=0.25)
    q = rng.uniform(-2, 2, (16, f, j))
    kin = FK(hand, jnp.asarray(q, jnp.float32))
    for i in range(q.shape[0]):
        joints, tips = _ref(hand, q[i])
        np.testing.assert_allclose(kin.joint_positions[i], joints, atol=5e-5)
        np.testing.assert_allclose(kin.fingertips[i], tips, atol=5e-5)
        # link rotations stay orthonormal
        r = np.asarray(kin.link_rotations[i])
        np.testing.assert_allclose(np.einsum("fjki,fjkl->fjil", r, r),
                                   np.broadcast_to(np.eye(3), r.shape), atol=1e-5)


def test_flat_genome_and_jit_equal_plain():
    hand = salisbury_hand()
    q = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, (3, 3)), jnp.float32)
    plain = forward_kinematics(hand, q)
    flat = FK1(hand, q.reshape(-1))
    jitted = FK1(hand, q)
    batched = FK(hand, q[None])
    for a, b, c, d in zip(plain, flat, jitted, batched, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
        np.testing.assert_allclose(a, c, atol=1e-6)
        np.testing.assert_allclose(a, d[0], atol=1e-6)


def test_axis_angle_matrix_matches_scipy():
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(4)
    ax = rng.normal(size=(20, 3))
    ax /= np.linalg.norm(ax, axis=-1, keepdims=True)
    ang = rng.uniform(-4, 4, 20)
    got = axis_angle_matrix(jnp.asarray(ax, jnp.float32), jnp.asarray(ang, jnp.float32))
    np.testing.assert_allclose(got, Rotation.from_rotvec(ax * ang[:, None]).as_matrix(),
                               atol=2e-6)


def test_padded_finger_with_fewer_joints():
    """A 2-joint finger padded to 3 joints with a zero-range, zero-offset joint."""
    hand = make_hand(base_positions=[[0, 0, 0]], base_rotations=[np.eye(3)],
                     joint_axes=[[[0, 1, 0], [0, 1, 0], [0, 1, 0]]],
                     joint_offsets=[[[0, 0, 0], [0, 0, 1], [0, 0, 0]]], tip_offset=[[0, 0, 1]],
                     lower=[[-1, -1, 0]], upper=[[1, 1, 0]], link_radius=0.1,
                     fingertip_radius=0.1)
    kin = FK1(hand, jnp.array([[np.pi / 2, 0.0, 0.0]]))
    np.testing.assert_allclose(kin.fingertips[0], [2, 0, 0], atol=1e-6)
    assert np.all(np.isfinite(np.asarray(kin.distal_directions)))


# ----------------------------------------------------------------------------- hands as data


def test_salisbury_declares_roles_and_palm_and_tree_map_keeps_them():
    from jaxgrasp.hands import PALM_BELOW_Z0, FingerRoles

    hand = salisbury_hand()
    assert hand.roles == FingerRoles(thumb=2, fingers=(0, 1))
    assert hand.roles.triangle == (0, 1, 2)
    np.testing.assert_array_equal(hand.palm_planes, PALM_BELOW_Z0)
    mapped = jax.tree.map(lambda x: x * 1, hand)
    assert mapped.roles == hand.roles and len(jax.tree.leaves(hand)) == 10
    assert FingerRoles().triangle is None and FingerRoles(thumb=1, fingers=(0,)).triangle is None


@pytest.mark.parametrize("bad, match", [
    (dict(roles="thumb"), "FingerRoles"),
    (dict(roles=None, palm_planes=np.zeros((1, 1, 3))), "palm_planes"),
    (dict(palm_planes=[[[0, 0, 0, 1.0]]]), "non-zero normals"),
    (dict(link_radius=[0.1, 0.1]), "link_radius"),
    (dict(link_sides=np.zeros((1, 2, 1, 3))), "link_sides"),
    (dict(link_sides=np.full((1, 2, 1, 2, 3), np.nan)), "link_sides"),
    (dict(link_sides=np.zeros((1, 2, 1, 2, 3)), link_side_radius=np.zeros((1, 2))),
     "link_side_radius"),
    (dict(link_sides=np.zeros((1, 2, 1, 2, 3)), link_side_radius=-np.ones((1, 2, 1))),
     "link_side_radius"),
])
def test_make_hand_validates_palm_roles_and_radii(bad, match):
    from jaxgrasp.hands import FingerRoles

    kw = dict(base_positions=[[0, 0, 0]], base_rotations=[np.eye(3)],
              joint_axes=[[[0, 1, 0], [0, 1, 0]]], joint_offsets=[[[0, 0, 0], [0, 0, 1]]],
              tip_offset=[[0, 0, 1]], lower=[[-1, -1]], upper=[[1, 1]], link_radius=0.1,
              fingertip_radius=0.1)
    kw.update(bad)
    with pytest.raises(ValueError, match=match):
        make_hand(**kw)
    with pytest.raises(ValueError, match="distinct fingers"):
        make_hand(**{**kw, "palm_planes": None, "link_radius": 0.1, "link_sides": None,
                     "link_side_radius": None, "roles": FingerRoles(thumb=3)})


SIDES = 0.12  # in, the side capsules' offset across the links of fingers 0 and 3


def _four_finger_hand(roles=None):
    """Four fingers of 2, 3, 2 and 2 joints (padded to 3) around a box-shaped palm; the
    links of fingers 0 and 3 are box-like (side capsules ``SIDES`` either side along y and a
    thin one along an edge)."""
    from jaxgrasp.hands import Finger, hand_from_fingers

    fingers = []
    for k, (x, y) in enumerate([(-1.2, 0.9), (-1.2, 0.0), (-1.2, -0.9), (1.2, 0.0)]):
        n = 3 if k == 1 else 2
        axes = [[0, 1, 0]] * n if n == 2 else [[0, 0, 1], [0, 1, 0], [0, 1, 0]]
        offsets = [[0, 0, 0.2], [0, 0, 1.5]] if n == 2 else [[0, 0, 0.2], [0, 0, 0], [0, 0, 1.5]]
        sides = side_r = None
        if k in (0, 3):  # two sides of the link's radius, one thin edge
            sides = [[[[0, s * SIDES, 0], [0, s * SIDES, length]] for s in (1, -1)]
                     + [[[0.1, 0.2, 0], [0.1, 0.2, length]]] for length in (1.5, 1.0)]
            side_r = [[0.2 + 0.01 * k] * 2 + [0.06]] * 2
        fingers.append(Finger(
            base_position=[x, y, 0.0], joint_axes=axes, joint_offsets=offsets,
            tip_offset=[0, 0, 1.2], lower=[-1.2] * n, upper=[1.2] * n,
            link_radius=0.2 + 0.01 * k, fingertip_radius=0.3 + 0.01 * k,
            base_rotation=rot_z_deg(180.0 if x > 0 else 0.0), link_sides=sides,
            link_side_radius=side_r))
    palm = [[[0, 0, 1, 0.0], [0, 0, -1, 0.5], [1, 0, 0, 1.5], [-1, 0, 0, 1.5],
             [0, 1, 0, 1.2], [0, -1, 0, 1.2]]]
    return hand_from_fingers(fingers, palm_planes=palm, roles=roles), fingers


def rot_z_deg(deg):
    from jaxgrasp.hands import rot_z

    return rot_z(np.deg2rad(deg))


def test_hand_from_fingers_pads_without_changing_the_chains():
    hand, fingers = _four_finger_hand()
    assert hand.lower.shape == (4, 3) and hand.link_radius.shape == (4, 3)
    sides = np.asarray(hand.link_sides)
    assert sides.shape == (4, 3, 3, 2, 3) and hand.link_side_radius.shape == (4, 3, 3)
    assert not sides[[1, 2]].any() and not sides[[0, 3], 0].any()  # none; the padding
    np.testing.assert_allclose(sides[0, 1:], np.asarray(fingers[0].link_sides), atol=1e-7)
    np.testing.assert_allclose(hand.link_side_radius[3, 1:], fingers[3].link_side_radius,
                               atol=1e-7)
    np.testing.assert_array_equal(hand.lower[0, 0], 0.0)
    np.testing.assert_array_equal(hand.upper[0, 0], 0.0)  # the padding joint is fixed
    rng = np.random.default_rng(5)
    q = rng.uniform(np.asarray(hand.lower), np.asarray(hand.upper), (8, 4, 3))
    kin = FK(hand, jnp.asarray(q, jnp.float32))
    for i in range(8):
        for f, fg in enumerate(fingers):
            n = len(fg.lower)
            joints, tips = fk_reference([fg.base_position], [fg.base_rotation],
                                        [fg.joint_axes], [fg.joint_offsets], [fg.tip_offset],
                                        q[i, f:f + 1, 3 - n:])
            np.testing.assert_allclose(kin.fingertips[i, f], tips[0], atol=5e-5)
            np.testing.assert_allclose(kin.joint_positions[i, f, 3 - n:], joints[0], atol=5e-5)


def test_any_hand_runs_through_the_fitness_jit_vmap_equal_plain():
    """A 4-finger hand with padded 2-joint fingers, per-finger radii, a box palm and no
    roles: every term and rule runs; jit and vmap equal plain calls."""
    from jaxgrasp import fitness as fit
    from jaxgrasp.objects import Box

    hand, _ = _four_finger_hand()
    box = Box((1.5, 1.5, 1.5), position=(0.0, 0.0, 2.6))
    rng = np.random.default_rng(6)
    q = jnp.asarray(rng.uniform(np.asarray(hand.lower), np.asarray(hand.upper), (6, 4, 3)),
                    jnp.float32)

    def one(q):
        ctx = fit.make_context(hand, q, box, fit.FitnessParams(sphere_radius=0.3))
        terms = {name: fn(ctx) for name, fn in fit.TERMS.items()}
        return terms, fit.feasibility(ctx)[1]

    batched = jax.jit(jax.vmap(one))(q)
    for i in (3,):  # one row, not the first (a plain call op by op is slow: seconds a row)
        plain = one(q[i])
        for name in plain[0]:
            tol = 2e-3 if name == "squeeze_rotation" else 1e-5
            np.testing.assert_allclose(plain[0][name], batched[0][name][i], rtol=tol, atol=tol)
            assert np.isfinite(float(plain[0][name])), name
        for name in plain[1]:
            assert bool(plain[1][name]) == bool(batched[1][name][i])
    # no roles: the layout rules do not apply, the others do
    assert np.all(np.asarray(batched[1]["finger_order"]))
    assert np.all(np.asarray(batched[1]["thumb_opposition"]))


def _box_sdf(x, half):
    """Signed distance (float64) of points ``x [..., 3]`` to an axis-aligned box at 0."""
    d = np.abs(x) - half
    out = np.linalg.norm(np.maximum(d, 0.0), axis=-1)
    return out + np.minimum(d.max(-1), 0.0)


def test_link_penetration_with_sides_against_sampled_capsules():
    """The link-penetration rule of a hand with side capsules equals a float64 reference:
    every link's axis and side axes (``p_j + R_j v``) sampled finely, their smallest signed
    distance to the box at least their capsule's radius less ``max_link_depth``; genomes
    within the sampling's error of the threshold are left out."""
    from jaxgrasp import fitness as fit
    from jaxgrasp import rules
    from jaxgrasp.objects import Box

    hand, _ = _four_finger_hand()
    half = np.array([0.4, 0.4, 0.2])
    box = Box(2 * half, position=(0.0, 0.0, 2.4))
    params = fit.FitnessParams(sphere_radius=0.3)
    rng = np.random.default_rng(12)
    q = rng.uniform(np.asarray(hand.lower), np.asarray(hand.upper), (256, 4, 3))
    ok = jax.jit(jax.vmap(lambda q: rules.rule_link_penetration(
        fit.make_context(hand, q, box, params))))(jnp.asarray(q, jnp.float32))
    kin = jax.tree.map(lambda a: np.asarray(a, np.float64),
                       FK(hand, jnp.asarray(q, jnp.float32)))
    sides = np.asarray(hand.link_sides, np.float64)
    side_r = np.asarray(hand.link_side_radius, np.float64)
    radius = np.asarray(hand.link_radius, np.float64)
    tip_r = np.asarray(hand.fingertip_radius, np.float64)
    t = np.linspace(0.0, 1.0, 801)[:, None]
    margin = np.zeros(len(q))
    for i in range(len(q)):
        worst = np.inf
        for f in range(4):
            for j in range(3):
                a, b = kin.segment_starts[i, f, j], kin.segment_ends[i, f, j]
                if np.linalg.norm(b - a) < 1e-9:
                    continue
                axes = []
                if j == 2:  # the distal axis stops where the fingertip sphere covers it
                    trim = np.sqrt(max(tip_r[f] ** 2 - radius[f, j] ** 2, 0.0))
                    length = np.linalg.norm(b - a)
                    b = a + (b - a) * max(length - trim, 0.0) / length
                axes.append((a, b, radius[f, j]))
                for s in range(sides.shape[2]):
                    if sides[f, j, s].any():
                        r = kin.link_rotations[i, f, j]
                        axes.append(tuple(kin.joint_positions[i, f, j] + r @ v
                                          for v in sides[f, j, s]) + (side_r[f, j, s],))
                for a, b, rs in axes:
                    pts = a + t * (b - a) - np.array([0.0, 0.0, 2.4])
                    worst = min(worst, _box_sdf(pts, half).min()
                                - (rs - params.max_link_depth))
        margin[i] = worst
    clear = np.abs(margin) > 2e-3
    assert clear.sum() > 200 and 0 < int(np.sum(margin[clear] >= 0)) < clear.sum()
    np.testing.assert_array_equal(np.asarray(ok)[clear], margin[clear] >= 0)
    # the sides matter: some genomes pass without them and fail with them
    plain = jax.jit(jax.vmap(lambda q: rules.rule_link_penetration(
        fit.make_context(hand._replace(link_sides=None), q, box, params))))(
        jnp.asarray(q, jnp.float32))
    assert np.any(np.asarray(plain) & ~np.asarray(ok))


def test_roles_free_hand_gets_the_generic_rules():
    from jaxgrasp import fitness as fit
    from jaxgrasp.hands import FingerRoles
    from jaxgrasp.objects import Box

    paper = salisbury_hand()
    free = paper._replace(roles=FingerRoles())
    box = Box((1.0, 1.0, 1.0), position=(0.0, 0.0, 3.0))
    rng = np.random.default_rng(8)
    q = jnp.asarray(rng.uniform(np.asarray(paper.lower), np.asarray(paper.upper),
                                (200, 3, 3)), jnp.float32)

    def rules(hand):
        return jax.jit(jax.vmap(lambda q: fit.feasibility(fit.make_context(hand, q, box))[1]))(q)

    with_roles, without = rules(paper), rules(free)
    assert not np.all(np.asarray(with_roles["finger_order"]))
    assert not np.all(np.asarray(with_roles["thumb_opposition"]))
    assert np.all(np.asarray(without["finger_order"]))
    assert np.all(np.asarray(without["thumb_opposition"]))
    for name in ("fingertip_separation", "link_collision", "palm", "fingertip_penetration",
                 "link_penetration"):
        np.testing.assert_array_equal(with_roles[name], without[name], err_msg=name)
        assert not np.all(np.asarray(without[name])) or name == "fingertip_penetration"


def test_palm_rule_of_several_solids_is_the_rule_of_one():
    """A palm of several solids takes the batched product; the same solid given twice must give
    the verdicts of the one-solid, point-by-point rule, genome by genome."""
    from jaxgrasp import fitness as fit
    from jaxgrasp.objects import Box

    hand, _ = _four_finger_hand()
    twice = hand._replace(palm_planes=np.concatenate([hand.palm_planes] * 2))
    box = Box((1.0, 1.0, 1.0), position=(0.0, 0.0, 4.0))
    lo, hi = np.asarray(hand.lower), np.asarray(hand.upper)
    q = jnp.asarray(lo + np.random.default_rng(0).random((4000, *lo.shape)) * (hi - lo),
                    jnp.float32)

    def palm(h):
        return jax.jit(jax.vmap(lambda g: fit.feasibility(fit.make_context(h, g, box),
                                                          ["palm"])[0]))(q)

    one, two = np.asarray(palm(hand)), np.asarray(palm(twice))
    assert 0.01 < one.mean() < 0.99  # both verdicts occur (about 3 % fail here)
    np.testing.assert_array_equal(two, one)


def _box_planes(center, half, rotation):
    """The six face planes ``(n, d)``, ``n . x <= d`` inside, of a rotated box."""
    rows = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = sign * rotation[:, axis]
            rows.append([*n, float(n @ np.asarray(center)) + half[axis]])
    return rows


@pytest.mark.parametrize("tilt_deg", [0.0, 23.0])
def test_palm_rule_of_several_solids_against_float64(tilt_deg):
    """A palm of three boxes (two sharing an orientation, tilted by ``tilt_deg`` about x, one
    about z; a padding row on one): the rule's verdicts are those of a float64 NumPy
    reference on the same link ends and fingertips, genome by genome, away from the
    threshold by float32 rounding."""
    from jaxgrasp import fitness as fit
    from jaxgrasp.hands import rot_z
    from jaxgrasp.kinematics import forward_kinematics
    from jaxgrasp.objects import Box

    hand, _ = _four_finger_hand()
    c, s = np.cos(np.deg2rad(tilt_deg)), np.sin(np.deg2rad(tilt_deg))
    rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    solids = [_box_planes([0.0, 0.0, 1.8], [0.3, 1.5, 0.4], rx),
              _box_planes([0.0, 1.0, 2.6], [0.5, 0.3, 0.4], rx),
              _box_planes([-0.8, 0.0, -0.3], [0.3, 0.4, 0.2], rot_z(0.4))
              + [[0.0, 0.0, 0.0, 0.0]]]
    solids = [rows + [[0.0, 0.0, 0.0, 0.0]] * (7 - len(rows)) for rows in solids]
    planes = np.asarray(solids)
    hand = hand._replace(palm_planes=planes)
    box = Box((1.0, 1.0, 1.0), position=(0.0, 0.0, 4.0))
    lo, hi = np.asarray(hand.lower), np.asarray(hand.upper)
    q = jnp.asarray(lo + np.random.default_rng(2).random((4000, *lo.shape)) * (hi - lo),
                    jnp.float32)
    got = np.asarray(jax.jit(jax.vmap(lambda g: fit.feasibility(
        fit.make_context(hand, g, box), ["palm"])[0]))(q))

    kin = jax.vmap(lambda g: forward_kinematics(hand, g))(q)
    ends = np.asarray(kin.segment_ends, np.float64)  # [N, F, J, 3]
    tips = np.asarray(kin.fingertips, np.float64)  # [N, F, 3]

    def clearance(x):  # [..., 3] -> [..., S]
        n, d = planes[..., :3].astype(np.float64), planes[..., 3].astype(np.float64)
        val = np.einsum("...c,skc->...sk", x, n) - d
        return np.where(n.any(-1), val, -np.inf).max(-1)

    r = np.asarray(hand.fingertip_radius, np.float64)
    margin_links = (clearance(ends).min(-1) - fit.FitnessParams().palm_clearance).min((-1, -2))
    margin_tips = (clearance(tips).min(-1) - r).min(-1)
    margin = np.minimum(margin_links, margin_tips)
    clear = np.abs(margin) > 1e-5
    assert 0.05 < (margin >= 0).mean() < 0.95  # both verdicts occur
    np.testing.assert_array_equal(got[clear], (margin >= 0)[clear])


def test_link_collision_gathered_is_the_unrolled_rule(monkeypatch):
    """Above ``_UNROLLED_PAIRS`` checked pairs the self-collision rule gathers its pairs into
    arrays (a five-finger hand); both forms give the same verdict, genome by genome."""
    from jaxgrasp import fitness as fit
    from jaxgrasp import rules
    from jaxgrasp.objects import Box

    hand, _ = _four_finger_hand()
    box = Box((1.0, 1.0, 1.0), position=(0.0, 0.0, 4.0))
    lo, hi = np.asarray(hand.lower), np.asarray(hand.upper)
    q = jnp.asarray(lo + np.random.default_rng(1).random((4000, *lo.shape)) * (hi - lo),
                    jnp.float32)

    def links():
        return np.asarray(jax.jit(jax.vmap(lambda g: fit.feasibility(
            fit.make_context(hand, g, box), ["link_collision"])[0]))(q))

    unrolled = links()
    monkeypatch.setattr(rules, "_UNROLLED_PAIRS", 0)
    gathered = links()
    assert 0.05 < unrolled.mean() < 0.95  # both verdicts occur
    np.testing.assert_array_equal(gathered, unrolled)


def test_palm_rule_reads_the_declared_palm():
    from jaxgrasp import fitness as fit
    from jaxgrasp.objects import Box

    hand, _ = _four_finger_hand()
    box = Box((1.0, 1.0, 1.0), position=(0.0, 0.0, 4.0))
    up = jnp.zeros((4, 3))
    into = up.at[0, 1].set(1.2).at[0, 2].set(1.2)  # finger 0 folds its tip into the palm
    palm = jax.jit(lambda q: fit.feasibility(fit.make_context(hand, q, box), ["palm"])[0])
    assert bool(palm(up))
    assert not bool(palm(into))
    # the same hand without a palm: nothing to hit
    no_palm = hand._replace(palm_planes=np.zeros((0, 1, 4), np.float32))
    assert bool(fit.feasibility(fit.make_context(no_palm, into, box), ["palm"])[0])
