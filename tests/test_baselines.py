"""The benchmark baselines compute the paper's fitness exactly as jaxgrasp does, and run."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import common, throughput
from benchmarks import numpy_baseline as nb
from jaxgrasp import fitness as fit


@pytest.fixture(scope="module")
def setup():
    _, problem, box, search = common.grasp_setup()
    return problem, box, search


@pytest.fixture(scope="module")
def jax_fitness(setup):
    """jaxgrasp's report of the paper's terms and every rule (the NumPy baseline's scope;
    ``problem.evaluate`` would also compile the weight-0 metrics)."""
    problem, box, _ = setup

    def report(q):
        ctx = problem.context(q, box)
        components = {name: fit.TERMS[name](ctx) for name in problem.weights}
        feasible, rules = fit.feasibility(ctx, problem.rules)
        return dict(fitness=problem.fitness(q, box)[0], feasible=feasible,
                    components=components, rules=rules)

    f = jax.jit(jax.vmap(report))
    return lambda q: f(jnp.asarray(q, jnp.float32))


def _random_genomes(problem, n, seed=0):
    lo, hi = np.asarray(problem.lower), np.asarray(problem.upper)
    rng = np.random.default_rng(seed)
    return (lo + rng.random((n, *lo.shape)) * (hi - lo)).astype(np.float32)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_numpy_fitness_matches_jaxgrasp(setup, jax_fitness, dtype):
    problem, box, _ = setup
    q = _random_genomes(problem, 2000)
    lo, hi = np.asarray(problem.lower), np.asarray(problem.upper)
    q = np.concatenate([q, np.stack([np.zeros_like(lo), lo, hi, (lo + hi) / 2])]).astype(
        np.float32)
    out = jax_fitness(q)
    pb = nb.make_problem(problem, box, dtype=dtype)
    value, feasible, comps, rules = nb.fitness(pb, q, components=True)
    assert value.dtype == dtype
    vj = np.asarray(out["fitness"])
    np.testing.assert_allclose(value, vj, rtol=1e-4, atol=1e-4)
    for name, v in comps.items():
        np.testing.assert_allclose(v, np.asarray(out["components"][name]), rtol=1e-4,
                                   atol=1e-4, err_msg=name)
    okj = np.asarray(out["feasible"])
    # float32 vs float64 rounding may flip a rule at an exact boundary: a tiny fraction at most
    assert np.mean(feasible != okj) <= 1e-3
    assert set(rules) == set(out["rules"])
    for name, v in rules.items():
        assert np.mean(v != np.asarray(out["rules"][name])) <= 1e-3, name
    assert 0 < okj.sum() < len(q)  # both feasible and infeasible genomes were compared


def test_numpy_fitness_matches_on_searched_grasps(setup, jax_fitness):
    """Grasps a search finds sit on faces, edges and corners: the delicate cases."""
    problem, box, _ = setup
    pb = nb.make_problem(problem, box)
    r = nb.run_ga(pb, 40, seed=1, batch=4, record_history=False)
    q = r.population.reshape(-1, *problem.lower.shape)
    out = jax_fitness(q)
    value, feasible = nb.fitness(pb, q)
    assert np.asarray(out["feasible"]).mean() > 0.5
    np.testing.assert_allclose(value, np.asarray(out["fitness"]), rtol=1e-4, atol=1e-4)
    assert np.mean(feasible != np.asarray(out["feasible"])) <= 1e-3


def test_single_genome_equals_batch(setup):
    problem, box, _ = setup
    pb = nb.make_problem(problem, box)
    q = _random_genomes(problem, 20, seed=3)
    v, ok = nb.fitness(pb, q)
    for i in range(len(q)):
        v1, ok1 = nb.fitness(pb, q[i:i + 1])
        assert v1.shape == (1,) and abs(v1[0] - v[i]) < 1e-5 and ok1[0] == ok[i]


def test_reflect_stays_in_bounds():
    lo, hi = np.array([-1.0, 0.0, 2.0]), np.array([1.0, 2.0, 2.0])
    x = np.array([[-5.3, 7.1, 9.0], [0.5, 1.0, -3.0]])
    y = nb.reflect(x, lo, hi)
    assert np.all((y >= lo) & (y <= hi))
    np.testing.assert_allclose(y[1], [0.5, 1.0, 2.0])
    np.testing.assert_allclose(nb.reflect(np.array([1.25]), np.array([0.0]), np.array([1.0])),
                               [0.75])


def test_numpy_ga_improves(setup):
    problem, box, _ = setup
    pb = nb.make_problem(problem, box)
    r = nb.run_ga(pb, 30, seed=0, batch=2)
    assert r.history.shape == (30, 2)
    assert np.all(r.best_feasible)
    assert np.all(r.history[-1] > r.history[0])
    assert np.all(np.diff(r.history, axis=0) >= 0)  # best so far never decreases
    assert r.evaluations == 400 * 11 + 30 * 796
    # the reported best is a real, feasible genome with that fitness
    v, ok = nb.fitness(pb, r.best_genome)
    np.testing.assert_allclose(v, r.best_fitness, rtol=1e-6)
    assert np.all(ok)
    lo, hi = pb.lower.ravel(), pb.upper.ravel()
    assert np.all((r.population >= lo) & (r.population <= hi))


def test_deap_baseline_runs(setup):
    from benchmarks import deap_baseline as db

    problem, box, _ = setup
    pb = nb.make_problem(problem, box)
    cfg = nb.GAConfig(population_size=20, init_rounds=2)
    best, history, evaluations, init_s = db.run_deap(pb, 3, seed=0, cfg=cfg)
    assert len(history) == 3 and np.isfinite(best)
    assert history[-1] >= history[0]
    assert evaluations == 20 * 3 + 3 * 36 and init_s > 0


@pytest.mark.slow  # every baseline compiled and run: a minute on 2 cores
def test_throughput_tiny_writes_json(tmp_path):
    path = tmp_path / "t.json"
    throughput.main(["--quick", "--tiny", "--no-evosax", "--json", str(path)])
    data = json.loads(path.read_text())
    assert data["mode"] == "tiny"
    assert data["machine"]["cpu_count"] >= 1 and data["machine"]["cpu_model"]
    assert "jax" in data["versions"] and "numpy" in data["versions"]
    assert data["equality_check"]["ok"]
    cases = {(c["case"], c["impl"].split()[0]) for c in data["cases"]}
    for want in [("paper", "jaxgrasp"), ("paper", "numpy"), ("paper", "deap"),
                 ("fitness", "jaxgrasp"), ("fitness", "numpy"), ("batch", "jaxgrasp"),
                 ("batch", "numpy")]:
        assert want in cases
    for c in data["cases"]:
        assert c["wall_s"] > 0 and c["evals_per_s"] > 0 and c["peak_rss_bytes"] > 0
        if c["impl"] == "jaxgrasp":
            assert c["compile_s"] > 0
    assert {t["met"] for t in data["targets"]} <= {True, False, None}
    assert len(data["targets"]) == 6


@pytest.mark.slow
def test_evosax_baseline_runs(setup):
    from benchmarks import evosax_baseline as eb

    if not eb.AVAILABLE:
        pytest.skip("evosax not installed")
    problem, box, _ = setup
    run, evals = eb.make_runner(problem, 20)
    best, genome, history = run(jax.random.key(0), box)
    assert evals == 400 * 21 and history.shape == (20,)
    value, feasible = problem.fitness(genome, box)
    assert bool(feasible) and abs(float(value) - float(best)) < 1e-4
