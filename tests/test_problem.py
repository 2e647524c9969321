"""GraspProblem: immutability, objective and weights, extra terms, the bound object, the
engine-facing fitness under jit/vmap."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import fitness as fit
from jaxgrasp.config import euler_to_matrix
from jaxgrasp.hands import salisbury_hand
from jaxgrasp.objectives import OBJECTIVES
from jaxgrasp.objects import Box, stack_boxes
from jaxgrasp.problem import GraspProblem

BOX = Box(size=(2.0, 1.5, 1.0), position=(0.0, 0.0, 3.2))
PROBLEM = GraspProblem()


def _population(n, seed=0, problem=PROBLEM):
    return jax.random.uniform(jax.random.key(seed), (n, *problem.genome_shape),
                              minval=problem.lower, maxval=problem.upper)


N = 256
POP = _population(N)
FIT = jax.jit(jax.vmap(PROBLEM.fitness, in_axes=(0, None)))
EVALUATE = jax.jit(jax.vmap(PROBLEM.evaluate, in_axes=(0, None)))


def test_defaults_and_bounds():
    p = PROBLEM
    np.testing.assert_allclose(p.lower, salisbury_hand().lower)
    np.testing.assert_allclose(p.upper, salisbury_hand().upper)
    assert p.lower.shape == (3, 3) and p.genome_shape == (3, 3)
    assert dict(p.weights) == fit.DEFAULT_WEIGHTS
    assert p.rules == fit.DEFAULT_RULES


def test_immutable_and_hashable():
    p = GraspProblem(objective={"sphere_area": 1.0})
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.weights = {}
    with pytest.raises(TypeError):
        p.weights["sphere_area"] = 3.0
    hash(p)  # identity hash: usable as a static jit argument
    q = p.replace(objective={"triangle_area": 2.0})
    assert dict(q.weights) == {"triangle_area": 2.0} and dict(p.weights) == {"sphere_area": 1.0}


def test_objective_gives_the_base_weights_and_weights_override_single_ones():
    """As the CLI's --objective and --weights: a preset (or a full dict) as the base, single
    weights replaced on top; a weight of 0 leaves the term out of the fitness."""
    assert dict(GraspProblem(objective="hold").weights) == dict(OBJECTIVES["hold"])
    p = GraspProblem(objective="paper", weights={"raccoon_angle": 3.0, "epsilon": 20.0,
                                                 "contact_planes": 0.0})
    assert dict(p.weights) == {**fit.DEFAULT_WEIGHTS, "raccoon_angle": 3.0, "epsilon": 20.0,
                               "contact_planes": 0.0}
    assert "contact_planes" not in p._active
    assert dict(GraspProblem(objective="paper+epsilon").weights) == dict(
        GraspProblem(weights={"epsilon": 20.0}).weights)
    # replace: the overrides stay on the same objective, a new objective drops them
    assert dict(p.replace(rules=()).weights) == dict(p.weights)
    assert dict(p.replace(objective="epsilon").weights) == {"epsilon": 1.0}
    assert dict(p.replace(weights={"sphere_area": 2.0}).weights) == {
        **fit.DEFAULT_WEIGHTS, "sphere_area": 2.0}
    assert "hold-fc" not in OBJECTIVES
    with pytest.raises(ValueError, match="unknown objective 'hold-fc'; objectives: paper"):
        GraspProblem(objective="hold-fc")


def test_validation_errors():
    with pytest.raises(ValueError, match="valid names"):
        GraspProblem(weights={"sphere_aera": 1.0})
    with pytest.raises(ValueError, match="valid rules"):
        GraspProblem(rules=("no_such_rule",))
    with pytest.raises(TypeError):
        GraspProblem(extra_terms={"bad": 3.0})
    with pytest.raises(ValueError, match="finite"):
        GraspProblem(weights={"sphere_area": float("nan")})


def test_fitness_is_weighted_sum_of_components():
    value, feasible = FIT(POP, BOX)
    out = EVALUATE(POP, BOX)
    assert value.shape == (N,) and value.dtype == jnp.float32 and feasible.dtype == jnp.bool_
    expect = sum(w * out["components"][k] for k, w in fit.DEFAULT_WEIGHTS.items())
    np.testing.assert_allclose(value, expect, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["fitness"], value, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(out["feasible"], feasible)
    rules = np.stack([np.asarray(v) for v in out["rules"].values()])
    np.testing.assert_array_equal(rules.all(axis=0), feasible)
    assert set(out["rules"]) == set(fit.RULES)
    assert out["kinematics"].fingertips.shape == (N, 3, 3)
    assert np.all(np.isfinite(np.asarray(value)))


def test_plain_jit_vmap_agree():
    # a small problem keeps the eager (op-by-op) call cheap
    p = GraspProblem(objective={"triangle_area": 1.0, "angle_spread": -1.0},
                     rules=("finger_order", "thumb_opposition"))
    q = POP[3]
    v_plain, f_plain = p.fitness(q, BOX)
    v_jit, f_jit = jax.jit(p.fitness)(q, BOX)
    v_vmap, f_vmap = jax.jit(jax.vmap(p.fitness, in_axes=(0, None)))(POP[:8], BOX)
    np.testing.assert_allclose(v_plain, v_jit, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v_plain, v_vmap[3], rtol=1e-5, atol=1e-6)
    assert bool(f_plain) == bool(f_jit) == bool(f_vmap[3])
    # the full default problem: jit of one genome == vmapped population
    v1, f1 = jax.jit(PROBLEM.fitness)(q, BOX)
    v, f = FIT(POP, BOX)
    np.testing.assert_allclose(v1, v[3], rtol=1e-5, atol=1e-6)
    assert bool(f1) == bool(f[3])
    # the no-rule problem is always feasible
    _, feasible = GraspProblem(objective={"triangle_area": 1.0}, rules=()).fitness(q, BOX)
    assert bool(feasible)


def test_evaluate_is_compiled_once_and_equals_op_by_op():
    # a small problem keeps the op-by-op call cheap
    p = GraspProblem(objective={"triangle_area": 1.0, "angle_spread": -1.0},
                     extra_terms={"tip_z": lambda ctx: jnp.mean(ctx.kin.fingertips[:, 2])},
                     rules=("finger_order", "thumb_opposition"))
    a = p.evaluate(POP[3], BOX)
    b = p.evaluate(POP[4], Box((1.0, 1.0, 1.0), (0.5, 0.0, 3.0)))  # same shapes: no recompile
    assert p._evaluate_jit._cache_size() == 1
    geometric = ("triangle_area", "angle_spread", "tip_z", "sphere_area", "contact_planes",
                 "raccoon_angle", "face_margin")
    # op by op: the fitness, the rules and the geometric terms (the solver-based metrics of
    # this random, rank-deficient grasp are ill-conditioned in float32; their jit/plain
    # agreement is tested in test_metrics.py, and they cost most of an op-by-op report)
    with jax.disable_jit():
        fitness, feasible = p.fitness(POP[3], BOX)
        ctx = p.context(POP[3], BOX)
        components = {k: p._terms[k](ctx) for k in geometric}
        _, rules = fit.feasibility(ctx, p.rules, p.extra_rules)
    assert a["weights"] == {"triangle_area": 1.0, "angle_spread": -1.0, "tip_z": 1.0}
    np.testing.assert_allclose(a["fitness"], fitness, rtol=1e-5, atol=1e-6)
    assert bool(a["feasible"]) == bool(feasible)
    assert set(geometric) < set(a["components"])
    for k in geometric:
        np.testing.assert_allclose(a["components"][k], components[k], rtol=1e-5, atol=1e-6)
    assert {k: bool(v) for k, v in a["rules"].items()} == {k: bool(v) for k, v in rules.items()}
    assert float(b["fitness"]) != float(a["fitness"])


def test_vmap_over_boxes():
    boxes = stack_boxes([BOX, Box((1.0, 1.0, 1.0), (0.5, 0.0, 3.0)), Box((3.0, 0.5, 0.5))])
    values, feasible = jax.jit(jax.vmap(PROBLEM.fitness, in_axes=(None, 0)))(POP[0], boxes)
    assert values.shape == (3,)
    v1, _ = jax.jit(PROBLEM.fitness)(POP[0], Box((1.0, 1.0, 1.0), (0.5, 0.0, 3.0)))
    np.testing.assert_allclose(values[1], v1, rtol=1e-5, atol=1e-6)


def test_drop_replace_and_add_terms():
    out = EVALUATE(POP, BOX)
    comps = out["components"]
    assert "sphere_area" in comps

    def reach(ctx):
        return -jnp.sum(jnp.abs(ctx.kin.fingertips[:, 2] - ctx.box.position[2]))

    # sphere_area etc. absent (dropped), contact_planes weight 0 (dropped), own term "reach"
    # (weight 1 by default) and the built-in triangle_area replaced by a constant
    p = GraspProblem(objective={"triangle_area": 0.5, "contact_planes": 0.0},
                     extra_terms={"reach": reach, "triangle_area": lambda c: 1.0})
    v, _ = jax.jit(jax.vmap(p.fitness, in_axes=(0, None)))(POP, BOX)
    tips = out["kinematics"].fingertips
    expect = 0.5 - jnp.sum(jnp.abs(tips[:, :, 2] - 3.2), axis=-1)
    np.testing.assert_allclose(v, expect, rtol=1e-5, atol=1e-5)
    assert dict(p.weights) == {"triangle_area": 0.5, "contact_planes": 0.0, "reach": 1.0}


def test_rule_selection_and_extra_rules():
    p = GraspProblem(rules=("link_collision",), extra_rules={"high": lambda c: jnp.all(
        c.kin.fingertips[:, 2] > 2.0)})
    # the report's rules and feasibility only (XLA drops its terms: a fast compile)
    out = jax.jit(jax.vmap(lambda q, box: {k: p.evaluate(q, box)[k] for k in ("rules", "feasible")},
                           in_axes=(0, None)))(POP, BOX)
    assert set(out["rules"]) == {"link_collision", "high"}
    np.testing.assert_array_equal(out["feasible"],
                                  np.asarray(out["rules"]["link_collision"])
                                  & np.asarray(out["rules"]["high"]))


def test_per_finger_sphere_radius():
    params = fit.FitnessParams(sphere_radius=jnp.array([0.5, 0.5, 0.0]))
    p = GraspProblem(params=params, objective={"sphere_area": 1.0})
    v, _ = jax.jit(p.fitness)(jnp.zeros((3, 3)), BOX)
    tips = jnp.array([[-1.0, 0.75, 3.414], [-1.0, -0.75, 3.414]])  # fingers 1, 2 at q = 0
    expect = jax.jit(fit.sphere_area)(BOX, tips, 0.5).sum()
    np.testing.assert_allclose(v, expect, rtol=1e-5, atol=1e-6)


def test_feasible_fraction_sane_on_random_population():
    """Random genomes: some feasible, some not (the rules are neither vacuous nor absolute)."""
    _, feasible = FIT(POP, Box((6.0, 6.0, 6.0), (0.0, 0.0, 50.0)))  # far away object
    frac = float(jnp.mean(feasible))
    assert 0.05 < frac < 0.95


def test_compiled_fitness_matches_components_and_plain():
    """Guards against wrong code from the compiler: the population fitness (one fused
    program) equals the weighted sum of the separately compiled components on many random
    genomes over the presets' boxes and a rotated one, and a few genomes evaluated op by
    op.  (jax 0.12.1's XLA:CPU once produced wrong totals for a sum written as a chain of
    slices in the raccoon term.)"""
    boxes = [Box((1.0, 1.0, 6.0), (0.0, 0.0, 3.75)), Box((1.0, 6.0, 1.0), (0.0, 0.0, 2.5)),
             Box((1.0, 1.0, 1.0), (0.0, 0.0, 2.75)),
             Box((2.2, 0.8, 1.3), (0.2, -0.1, 2.9), euler_to_matrix((30.0, -50.0, 75.0)))]
    pb = PROBLEM
    q = jax.random.uniform(jax.random.key(7), (len(boxes), 1500, *pb.genome_shape),
                           minval=pb.lower, maxval=pb.upper)
    over_boxes = jax.jit(jax.vmap(jax.vmap(pb.fitness, in_axes=(0, None))))
    value, feasible = jax.block_until_ready(over_boxes(q, stack_boxes(boxes)))
    # the components one box at a time (each its own compiled call): the same arithmetic as
    # the fused program above, compiled separately
    # (the weighted components only: XLA drops the others, and compiles fast)
    weighted = {k: w for k, w in pb.weights.items() if w}
    components = jax.jit(jax.vmap(
        lambda g, box: {k: pb.evaluate(g, box)["components"][k] for k in weighted},
        in_axes=(0, None)))
    for b, box in enumerate(boxes):
        out = jax.block_until_ready(components(q[b], box))
        expect = sum(w * np.asarray(out[k]) for k, w in weighted.items())
        np.testing.assert_allclose(value[b], expect, rtol=1e-5, atol=1e-5)
    for b, box in enumerate(boxes):
        v, f = pb.fitness(q[b, 11 * b], box)
        np.testing.assert_allclose(v, value[b, 11 * b], rtol=1e-5, atol=1e-5)
        assert bool(f) == bool(feasible[b, 11 * b])


def test_the_bound_object():
    """``GraspProblem(hand, obj)``: calls without an object use the bound one; the search and
    the report make the thick-box promise where the bound object is thick."""
    p = GraspProblem(salisbury_hand(), BOX, objective={"triangle_area": 1.0},
                     rules=("finger_order",))
    q = POP[5]
    np.testing.assert_allclose(jax.jit(lambda q: p.fitness(q)[0])(q), p.fitness(q, BOX)[0],
                               rtol=1e-6)
    assert not p.params.thick_box and p.params_for().thick_box  # half extents >= 0.375 in
    assert not p.params_for(Box((0.5, 1.0, 1.0))).thick_box
    assert not GraspProblem(params=fit.FitnessParams(sphere_radius=0.6)).replace(
        obj=BOX).params_for().thick_box
    with pytest.raises(ValueError, match="no object"):
        GraspProblem().fitness(q)
