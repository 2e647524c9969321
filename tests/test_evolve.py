"""Tests of the evolution engine (jaxgrasp.evolve) on toy fitness functions."""

import concurrent.futures
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxgrasp import evolve
from jaxgrasp.evolve import GeneticSearch, load_state, run_batch, save_state

LO = -5.0 * jnp.ones((3, 3))
HI = 5.0 * jnp.ones((3, 3))
TARGET = jnp.array([[0.3, -1.2, 2.0], [1.0, 0.0, -0.5], [-2.5, 4.0, 0.7]])


def shifted_sphere(x, target=TARGET):
    return -jnp.sum((x - target) ** 2)


def rastrigin(x):
    x = x.ravel()
    return -(10.0 * x.size + jnp.sum(x**2 - 10.0 * jnp.cos(2 * jnp.pi * x)))


def assert_same_run(a, b):
    """Same genomes bit for bit; fitness values equal up to float32 rounding.

    Under vmap XLA may reduce a fitness' sum in another order, so a value can differ in its last
    bit; the genomes (and so every selection decision) must still agree exactly.
    """
    np.testing.assert_array_equal(a.state.population, b.state.population)
    np.testing.assert_array_equal(a.state.best_genome, b.state.best_genome)
    np.testing.assert_array_equal(a.state.feasible, b.state.feasible)
    np.testing.assert_allclose(a.state.fitness, b.state.fitness, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.history.best, b.history.best, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.history.mean, b.history.mean, rtol=1e-6, atol=1e-6)


def close(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), rtol=2e-6,
                                   atol=2e-6)


def tree_equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


@pytest.fixture(scope="module")
def search():
    return GeneticSearch(shifted_sphere, LO, HI, population_size=64)


def test_solves_shifted_sphere():
    s = GeneticSearch(shifted_sphere, LO, HI, population_size=100)
    r = s.run(jax.random.key(0), 1500)
    assert bool(r.best_feasible)
    np.testing.assert_allclose(r.best_genome, TARGET, atol=1e-3)
    assert float(r.best_fitness) > -1e-5


def test_solves_rastrigin_9d():
    lo, hi = -5.12 * jnp.ones((3, 3)), 5.12 * jnp.ones((3, 3))
    schedule = optax.exponential_decay(0.1, 3000, 0.01)
    s = GeneticSearch(rastrigin, lo, hi, population_size=400, mutation_scale=schedule,
                      mutation_rate=0.2)
    r = s.run(jax.random.key(1), 3000)
    # The global minimum is 0 at the origin; the nearest local minima are at 1.0.
    assert float(r.best_fitness) > -1e-3
    np.testing.assert_allclose(r.best_genome, 0.0, atol=2e-3)


def test_minimize_sense():
    s = GeneticSearch(lambda x: jnp.sum((x - TARGET) ** 2), LO, HI, population_size=64,
                      maximize=False)
    r = s.run(jax.random.key(0), 400)
    assert float(r.best_fitness) < 1e-3
    assert float(r.history.best[-1]) == float(r.best_fitness)
    assert np.all(np.diff(np.asarray(r.history.best)) <= 0)  # best so far never worsens


def test_vmap_over_keys_equals_separate_runs(search):
    keys = jax.random.split(jax.random.key(3), 8)
    batched = jax.vmap(lambda k: search.run(k, 50))(keys)
    for i in range(8):
        single = search.run(keys[i], 50)
        assert_same_run(jax.tree_util.tree_map(lambda x, i=i: x[i], batched), single)


def test_vmap_over_problem_data(search):
    targets = jnp.stack([TARGET, -TARGET, 0.5 * TARGET])
    s = GeneticSearch(shifted_sphere, LO, HI, population_size=64)
    res = jax.vmap(lambda t: s.run(jax.random.key(0), 300, t))(targets)
    for i in range(3):
        np.testing.assert_allclose(res.best_genome[i], targets[i], atol=2e-2)
        assert_same_run(jax.tree_util.tree_map(lambda x, i=i: x[i], res),
                        s.run(jax.random.key(0), 300, targets[i]))


def test_jit_equals_eager(search):
    key = jax.random.key(4)
    # Compiled code may fuse a multiply and an add (one rounding instead of two), so values
    # agree to float32 rounding rather than bit for bit.
    with jax.disable_jit():
        eager = search.run(key, 3)
    close(eager, search.run(key, 3))
    st = search.init(key)
    with jax.disable_jit():
        eager_step = search.step(key, st)
    close(eager_step, search.step(key, st))


def test_no_recompilation_on_second_call():
    traces = []

    def fitness(x):
        traces.append(1)  # runs once per trace, never per call
        return -jnp.sum(x**2)

    s = GeneticSearch(fitness, LO, HI, population_size=32)
    s.run(jax.random.key(0), 20)
    n = len(traces)
    s.run(jax.random.key(1), 20)
    st = s.init(jax.random.key(0))
    s.step(jax.random.key(0), st)
    n_step = len(traces)
    s.step(jax.random.key(1), s.step(jax.random.key(0), st))
    assert len(traces) == n_step and n_step > n
    s.run(jax.random.key(2), 20)
    assert s._run._cache_size() == 1


def test_config_is_immutable_and_new_config_retraces():
    s1 = GeneticSearch(shifted_sphere, LO, HI, population_size=32, mutation_rate=0.0,
                       crossover_rate=0.0)
    with pytest.raises(AttributeError):
        s1.config.population_size = 10
    s2 = GeneticSearch(shifted_sphere, LO, HI, population_size=32, mutation_rate=0.5)
    r1, r2 = s1.run(jax.random.key(0), 30), s2.run(jax.random.key(0), 30)
    assert not np.array_equal(r1.state.population, r2.state.population)


def test_reproducible_bit_for_bit(search):
    # 50 generations: the program test_vmap_over_keys_equals_separate_runs compiled
    a = search.run(jax.random.key(7), 50)
    b = search.run(jax.random.key(7), 50)
    assert tree_equal(a, b)


@pytest.mark.parametrize("bounds", ["reflect", "clip"])
@pytest.mark.parametrize("mutation", ["gaussian", "uniform"])
def test_genomes_stay_in_bounds(bounds, mutation):
    lo = jnp.array([[-1.0, 0.0, 0.0], [-0.5, -2.0, 1.0], [0.0, 0.0, 0.0]])
    hi = jnp.array([[1.0, 1.0, 2.0], [0.5, 2.0, 1.0], [3.0, 0.1, 0.0]])  # two zero-width genes
    # The optimum lies far outside the bounds, pushing every gene against them.
    s = GeneticSearch(lambda x: jnp.sum(x * 100.0), lo, hi, population_size=50,
                      mutation_scale=2.0, mutation_rate=0.5, bounds=bounds, mutation=mutation)
    state = s.init(jax.random.key(0))

    def body(state, i):
        state = s.step(jax.random.fold_in(jax.random.key(1), i), state)
        pop = state.population.reshape(-1, 3, 3)
        ok = jnp.all((pop >= lo) & (pop <= hi))
        return state, ok

    state, ok = jax.lax.scan(body, state, jnp.arange(2000))
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(s.genome(state.best_genome), hi, atol=0.05)


def test_infeasible_never_survive():
    def fitness(x):  # infeasible half-space, and NaN in another region
        value = -jnp.sum((x - TARGET) ** 2)
        value = jnp.where(x[0, 0] < -4.0, jnp.nan, value)
        return value, x[1, 1] > 0.5

    s = GeneticSearch(fitness, LO, HI, population_size=60, mutation_rate=0.3)
    state = s.init(jax.random.key(0))
    pop = state.population.reshape(-1, 3, 3)
    assert bool(jnp.all(state.feasible)) and bool(jnp.all(pop[:, 1, 1] > 0.5))

    def body(state, i):
        state = s.step(jax.random.fold_in(jax.random.key(5), i), state)
        pop = state.population.reshape(-1, 3, 3)
        ok = (jnp.all(state.feasible) & jnp.all(pop[:, 1, 1] > 0.5)
              & jnp.all(pop[:, 0, 0] >= -4.0) & ~jnp.any(jnp.isnan(state.fitness)))
        return state, ok

    state, ok = jax.lax.scan(body, state, jnp.arange(300))
    assert bool(jnp.all(ok))
    r = s.run(jax.random.key(0), 300)
    assert np.all(np.asarray(r.history.feasible_fraction) == 1.0)


def test_all_infeasible_reports_no_best():
    s = GeneticSearch(lambda x: (jnp.sum(x), False), LO, HI, population_size=16)
    r = s.run(jax.random.key(0), 5)
    assert not bool(r.best_feasible)
    assert np.all(np.asarray(r.history.feasible_fraction) == 0.0)


def is_subtree_swap(moved, max_groups):
    """True when ``moved`` [groups, nodes] marks, in 1..max_groups groups, a node and all its
    distal nodes."""
    changed = np.flatnonzero(moved.any(axis=1))
    if not 1 <= len(changed) <= max_groups:
        return False
    for g in changed:
        cut = np.flatnonzero(moved[g])[0]
        if not (moved[g, cut:].all() and not moved[g, :cut].any()):
            return False
    return True


@pytest.mark.parametrize("groups", [1, 2])
def test_subtree_crossover_moves_exactly_the_chosen_subtree(groups):
    n_groups, nodes = 4, 3
    lo, hi = jnp.zeros((n_groups, nodes)), 1e6 * jnp.ones((n_groups, nodes))
    s = GeneticSearch(lambda x: 0.0, lo, hi, population_size=40, crossover_rate=1.0,
                      mutation_rate=0.0, crossover_groups=groups, num_elites=0)
    state = s.init(jax.random.key(0))
    # Individual i carries genes 1000 * i + gene index, so every gene names its parent.
    genes = np.arange(n_groups * nodes)
    pop = 1000.0 * np.arange(40)[:, None] + genes[None, :]
    state = state._replace(population=jnp.asarray(pop, jnp.float32))
    kids = np.asarray(s._breed(jax.random.key(1), state)).reshape(-1, 2, n_groups, nodes)
    parent = (kids // 1000).astype(int)
    assert np.array_equal(kids % 1000, np.broadcast_to(genes.reshape(n_groups, nodes),
                                                        kids.shape))
    swapped_any = False
    for c1, c2 in parent:
        ids = set(c1.ravel()) | set(c2.ravel())
        assert len(ids) <= 2
        if len(ids) == 1:  # both parents were the same individual
            continue
        # siblings are complementary: at every gene one child has each parent's value
        assert np.all(c1 != c2)
        if len(set(c1.ravel())) == 1:  # no crossover point was taken (cannot happen at rate 1)
            raise AssertionError("a pair was not crossed")
        swapped_any = True
        # Read the child as "parent A with a subtree of parent B"; either parent may be A.
        moved = c1 != c1[0, 0]
        assert is_subtree_swap(moved, groups) or is_subtree_swap(~moved, groups)
    assert swapped_any


def test_subtree_crossover_with_extra_leaf():
    lower = {"fingers": jnp.zeros((3, 3)), "wrist": jnp.zeros(6)}
    upper = {"fingers": jnp.ones((3, 3)), "wrist": jnp.ones(6)}
    s = GeneticSearch(lambda g: jnp.sum(g["fingers"]) + jnp.sum(g["wrist"]), lower, upper,
                      population_size=32, crossover_rate=1.0, mutation_rate=0.0)
    state = s.init(jax.random.key(0))
    kids = np.asarray(s._breed(jax.random.key(1), state))
    parents = np.asarray(state.population)
    # every child's wrist is one parent's wrist, whole
    for kid in kids:
        assert any(np.array_equal(kid[9:], p[9:]) for p in parents)
    s = GeneticSearch(s.fitness, lower, upper, population_size=32)
    r = s.run(jax.random.key(0), 300)
    assert set(r.best_genome) == {"fingers", "wrist"}
    assert r.best_genome["wrist"].shape == (6,)
    assert float(r.best_fitness) > 14.9


@pytest.mark.parametrize("kwargs", [
    dict(crossover="uniform"), dict(mutation="uniform"), dict(keep_better_sibling=False),
    dict(num_elites=0), dict(tournament_size=1), dict(bounds="clip"),
    dict(mutation_rate=jnp.full((3, 3), 0.2)), dict(mutation_scale=jnp.full((3, 3), 0.05)),
])
def test_variants_converge(kwargs):
    s = GeneticSearch(shifted_sphere, LO, HI, population_size=64, **kwargs)
    r = s.run(jax.random.key(0), 400)
    assert float(r.best_fitness) > -0.05, kwargs


def test_ask_tell_equals_step(search):
    key = jax.random.key(9)
    state = search.init(key)
    pop, st = search.ask(key, state)
    assert jax.tree_util.tree_leaves(pop)[0].shape == (search.num_offspring, 3, 3)
    values = jax.vmap(shifted_sphere)(pop)
    told = search.tell(st, pop, values)
    close(told, search.step(key, state))


def test_ask_tell_without_fitness():
    s = GeneticSearch(None, LO, HI, population_size=40)
    state = s.init(jax.random.key(0))
    for i in range(200):
        pop, state = s.ask(jax.random.key(i), state)
        values = np.asarray(jax.vmap(shifted_sphere)(pop))  # evaluated outside JAX
        state = s.tell(state, pop, values)
    assert float(state.best_fitness) > -0.1
    assert int(state.generation) == 200


def test_chunked_run_equals_single_run(search, tmp_path):
    key = jax.random.key(11)
    # 50 = 20 + 30 generations: the fixture's search compiles 50 and 20 for other tests too
    whole = search.run(key, 50)
    part = search.run(key, 20)
    path = tmp_path / "state.npz"
    save_state(path, part.state)
    resumed = search.run(key, 30, state=load_state(path))
    assert tree_equal(resumed.state, whole.state)
    np.testing.assert_array_equal(
        np.concatenate([part.history.best, resumed.history.best]), whole.history.best)
    assert not os.path.exists(str(path) + ".tmp")
    # compiled ahead of time from shapes alone, in other threads: run's programs
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        fresh = pool.submit(search.compile_run, key, 20)
        rest = pool.submit(search.compile_run, key, 30,
                           state=jax.eval_shape(lambda: search.run(key, 20).state))
        ahead = fresh.result()(key, None)
        assert tree_equal(ahead.state, part.state)
        assert tree_equal(rest.result()(key, ahead.state).state, whole.state)
    with pytest.raises(ValueError, match="num_generations"):
        search.compile_run(key, -1)


@pytest.mark.parametrize("unroll", [2, 4])
def test_unrolled_loop_gives_the_same_run(search, unroll):
    """``unroll`` only changes how the generation loop is compiled (7 generations: the
    last iteration is a partial one): the same genomes, the fitness up to float32 rounding
    (XLA may fuse an unrolled body's arithmetic differently)."""
    key = jax.random.key(5)
    unrolled = GeneticSearch(shifted_sphere, LO, HI, population_size=64, unroll=unroll)
    a, b = search.run(key, 7), unrolled.run(key, 7)
    for name in ("population", "feasible", "best_genome", "generation", "evaluations"):
        np.testing.assert_array_equal(getattr(a.state, name), getattr(b.state, name), name)
    np.testing.assert_allclose(a.state.fitness, b.state.fitness, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.history.best, b.history.best, rtol=1e-6, atol=1e-6)


def test_load_state_rejects_other_files(tmp_path):
    path = tmp_path / "x.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(ValueError, match="not a jaxgrasp checkpoint"):
        load_state(path)


@pytest.mark.parametrize("bad, match", [
    (dict(population_size=1), "population_size"),
    (dict(num_elites=400), "num_elites"),
    (dict(tournament_size=0), "tournament_size"),
    (dict(crossover="onepoint"), "crossover"),
    (dict(mutation="cauchy"), "mutation"),
    (dict(bounds="wrap"), "bounds"),
    (dict(crossover_rate=1.5), "crossover_rate"),
    (dict(unroll=0), "unroll"),
])
def test_bad_config_is_rejected(bad, match):
    kwargs = dict(population_size=400)
    kwargs.update(bad)
    with pytest.raises(ValueError, match=match):
        GeneticSearch(shifted_sphere, LO, HI, **kwargs)


def test_bad_bounds_are_rejected():
    with pytest.raises(ValueError, match="lower bound"):
        GeneticSearch(shifted_sphere, HI, LO)
    with pytest.raises(ValueError, match="finite"):
        GeneticSearch(shifted_sphere, LO, HI.at[0, 0].set(jnp.inf))


def test_random_numbers_are_uniform_and_normal():
    u = np.asarray(evolve._uniform(jax.random.key(0), (200_000,)))
    assert 0.0 <= u.min() and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 3e-3 and abs(u.var() - 1 / 12) < 1e-3
    counts = np.histogram(u, bins=20, range=(0, 1))[0]
    assert np.all(np.abs(counts / 10_000 - 1) < 0.05)
    z = np.asarray(evolve._normal(jax.random.key(1), (200_000,)))
    assert abs(z.mean()) < 0.01 and abs(z.var() - 1) < 0.01
    # neighbouring draws are uncorrelated
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < 0.01


def test_run_batch_matches_vmap(search):
    keys = jax.random.split(jax.random.key(0), 6)
    batched = run_batch(search, keys, num_generations=20)
    plain = jax.vmap(lambda k: search.run(k, 20))(keys)
    assert_same_run(batched, plain)
    targets = jnp.stack([TARGET * (i / 6) for i in range(6)])
    per_problem = run_batch(search, keys, targets, num_generations=20)
    assert per_problem.best_genome.shape == (6, 3, 3)
    again = run_batch(search, jax.random.split(jax.random.key(1), 6), targets, num_generations=20)
    assert again.best_genome.shape == (6, 3, 3)
    assert search._batched(20, (0,), 1, None)._cache_size() == 1  # the 2nd call reused it


@pytest.mark.parametrize("chunk", [1, 4, None])
def test_run_batch_chunks_match_vmap(search, chunk):
    """Chunks of searches run one after another (lax.map) give the vmapped results; B = 6
    with chunk 4 is padded to 8 and trimmed."""
    keys = jax.random.split(jax.random.key(2), 6)
    targets = jnp.stack([TARGET * (i / 6) for i in range(6)])
    # 20 generations: chunk None is the per-problem program of test_run_batch_matches_vmap
    chunked = run_batch(search, keys, targets, num_generations=20, chunk_size=chunk)
    plain = jax.vmap(lambda k, t: search.run(k, 20, t))(keys, targets)
    assert chunked.best_genome.shape == (6, 3, 3)
    # another compiled program: XLA may contract the mutation arithmetic differently, so
    # genes agree to float32 rounding rather than bit for bit
    np.testing.assert_allclose(chunked.state.population, plain.state.population, atol=1e-5)
    np.testing.assert_allclose(chunked.best_fitness, plain.best_fitness, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(chunked.history.best, plain.history.best, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("bad", [0, -2, 1.5, "big", True])
def test_run_batch_rejects_bad_chunk_size(search, bad):
    with pytest.raises(ValueError, match="chunk_size"):
        run_batch(search, jax.random.split(jax.random.key(0), 4), num_generations=2,
                  chunk_size=bad)


@pytest.mark.parametrize("chunk", [None, 2])
def test_run_batch_continues_a_batched_state(search, chunk, tmp_path):
    """``run_batch(state=...)`` continues every search: a batch split into calls of fewer
    generations, saved and loaded between them, equals one call (B = 3 with chunk 2 pads the
    state too), and search i is ``search.run(keys[i])``."""
    keys = jax.random.split(jax.random.key(5), 3)
    whole = run_batch(search, keys, num_generations=20, chunk_size=chunk)
    part = run_batch(search, keys, num_generations=8, chunk_size=chunk)
    path = tmp_path / "batch.npz"
    save_state(path, part.state)
    rest = run_batch(search, keys, num_generations=12, chunk_size=chunk, state=load_state(path))
    assert rest.state.population.shape == (3, 64, 9)
    np.testing.assert_array_equal(rest.state.generation, [20, 20, 20])
    assert tree_equal(rest.state, whole.state)
    np.testing.assert_array_equal(
        np.concatenate([part.history.best, rest.history.best], axis=1), whole.history.best)
    for i in range(3):  # another compiled program: float32 rounding (see the test above)
        single = search.run(keys[i], 20)
        np.testing.assert_allclose(rest.best_genome[i], single.best_genome, atol=1e-5)
        np.testing.assert_allclose(rest.best_fitness[i], single.best_fitness, rtol=1e-5)


def test_run_batch_rejects_a_state_of_another_batch(search):
    keys = jax.random.split(jax.random.key(0), 2)
    single = search.init(keys[0])
    with pytest.raises(ValueError, match="leading axis of 2"):
        run_batch(search, keys, num_generations=2, state=single)


def test_best_index_ranks_as_the_engine():
    """Feasible first, then the better fitness in the search's sense; NaN is infeasible; ties
    go to the first; nothing feasible gives 0; batched over leading axes."""
    s = GeneticSearch(shifted_sphere, LO, HI, population_size=8)
    fit = jnp.array([3.0, 5.0, 5.0, 9.0, jnp.nan])
    feas = jnp.array([True, True, True, False, True])
    assert int(s.best_index(fit, feas)) == 1
    assert int(s.best_index(jnp.full(3, -jnp.inf), jnp.zeros(3, bool))) == 0
    low = GeneticSearch(shifted_sphere, LO, HI, population_size=8, maximize=False)
    assert int(low.best_index(fit, feas)) == 0
    np.testing.assert_array_equal(
        s.best_index(np.array([[1.0, 2.0], [4.0, 3.0]]), np.ones((2, 2), bool)), [1, 0])
    # rank: the whole order, best first, stable; its first entry is best_index
    np.testing.assert_array_equal(s.rank(fit, feas), [1, 2, 0, 3, 4])
    np.testing.assert_array_equal(low.rank(fit, feas), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(
        s.rank(np.array([[1.0, 2.0], [4.0, 3.0]]), np.ones((2, 2), bool)), [[1, 0], [0, 1]])


SHARD_SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np, sys
    from jaxgrasp.evolve import GeneticSearch, run_batch
    def f(x, t):
        return -jnp.sum((x - t) ** 2)
    s = GeneticSearch(f, -5 * jnp.ones((3, 3)), 5 * jnp.ones((3, 3)), population_size=40)
    keys = jax.random.split(jax.random.key(0), 10)
    targets = jnp.linspace(-1, 1, 10)[:, None, None] * jnp.ones((10, 3, 3))
    r = run_batch(s, keys, targets, num_generations=30, chunk_size=int(sys.argv[3]))
    assert len(jax.local_devices()) == int(sys.argv[2]), jax.local_devices()
    np.savez(sys.argv[1], genome=r.best_genome, fitness=r.best_fitness,
             population=r.state.population, ndev=len(r.best_fitness.sharding.device_set))
""")


def test_sharded_batch_is_independent_of_device_count(tmp_path):
    script = tmp_path / "shard.py"
    script.write_text(SHARD_SCRIPT)
    results = {}
    # (devices, chunk size): one vmap on one device; 4 devices x (2 chunks of 2) after padding
    for ndev, chunk in ((1, 10), (4, 2)):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={ndev}",
                   JAX_PLATFORMS="cpu")
        out = tmp_path / f"r{ndev}.npz"
        subprocess.run([sys.executable, str(script), str(out), str(ndev), str(chunk)],
                       check=True, env=env)
        results[ndev] = np.load(out)
    assert int(results[4]["ndev"]) == 4
    for name in ("genome", "population"):  # float32 rounding of another compiled program
        np.testing.assert_allclose(results[1][name], results[4][name], atol=1e-5)
    np.testing.assert_allclose(results[1]["fitness"], results[4]["fitness"], rtol=1e-5, atol=1e-6)


def test_refill_sources_copy_feasible_in_turn():
    ok = np.array([False, True, False, False, True, True, False, False])
    src, count = evolve._refill_sources(jnp.asarray(ok))
    # the j-th infeasible slot gets the (j mod 3)-th feasible one: rows 1, 4, 5, 1, 4
    np.testing.assert_array_equal(src, [1, 1, 4, 5, 4, 5, 1, 4])
    assert int(count) == 3
    src, count = evolve._refill_sources(jnp.zeros(5, bool))
    np.testing.assert_array_equal(src, np.arange(5))
    assert int(count) == 0


def _refill_reference(ok):
    """The compaction rule by a Python loop: the j-th slot that is not ok gets the (j mod
    count)-th ok one; every slot keeps its own when none is ok."""
    good = [i for i, o in enumerate(ok) if o]
    if not good:
        return list(range(len(ok))), 0
    src, j = [], 0
    for i, o in enumerate(ok):
        if o:
            src.append(i)
        else:
            src.append(good[j % len(good)])
            j += 1
    return src, len(good)


@pytest.mark.parametrize("n", [1, 7, 400, 797])
@pytest.mark.parametrize("form", ["scatter", "search"])
def test_refill_forms_equal_the_rule(n, form):
    """Each form of the compaction (under vmap and jit) gives the rule's sources, also with
    no and with every slot feasible."""
    rng = np.random.default_rng(n)
    ok = rng.random((5, n)) < np.array([0.0, 0.1, 0.5, 0.9, 1.0])[:, None]
    fn = getattr(evolve, f"_refill_by_{form}")
    src, count = jax.jit(jax.vmap(fn))(jnp.asarray(ok))
    for b in range(5):
        expect, expect_count = _refill_reference(ok[b])
        assert int(count[b]) == expect_count
        if expect_count:
            np.testing.assert_array_equal(np.where(ok[b], np.arange(n), src[b]), expect)


@pytest.mark.parametrize("branch", ["cpu", "default"])
def test_refill_sources_on_each_platform_branch(branch):
    rng = np.random.default_rng(3)
    ok = rng.random((4, 400)) < np.array([0.0, 0.3, 0.8, 1.0])[:, None]
    with evolve._platform_forms(branch):
        src, count = jax.jit(jax.vmap(evolve._refill_sources))(jnp.asarray(ok))
    for b in range(4):
        expect, expect_count = _refill_reference(ok[b])
        assert int(count[b]) == expect_count
        np.testing.assert_array_equal(src[b], expect)


def test_first_best_and_pick_forms_equal_the_rule():
    """Both platform forms of the tournament winner (the first entrant of the best score) and
    of the sibling pick (row 2 i + second[i]) give the rule's result."""
    rng = np.random.default_rng(4)
    entrants = rng.integers(0, 50, (30, 2, 3)).astype(np.int32)
    score = rng.integers(0, 3, (30, 2, 3)).astype(np.float32)  # many ties
    score[0, 0] = -np.inf
    expect = np.take_along_axis(entrants, np.argmax(score, -1)[..., None], -1)[..., 0]
    for form in (evolve._first_best_select, evolve._first_best_reduce):
        np.testing.assert_array_equal(form(jnp.asarray(entrants), jnp.asarray(score)), expect)
    second = rng.random(30) < 0.5
    rows = rng.normal(size=(60, 4)).astype(np.float32)
    flags = rng.random(60) < 0.5
    want = 2 * np.arange(30) + second
    for form in (evolve._pick_by_select, evolve._pick_by_gather):
        got = form(jnp.asarray(second), jnp.asarray(rows), jnp.asarray(flags))
        np.testing.assert_array_equal(got[0], rows[want])
        np.testing.assert_array_equal(got[1], flags[want])


def test_platform_forms_is_scoped_and_checked():
    with evolve._platform_forms("default"):
        assert evolve._FORMS.get() == "default"
    assert evolve._FORMS.get() is None
    with pytest.raises(ValueError, match="platform"):
        with evolve._platform_forms("gpu"):
            pass


@pytest.mark.parametrize("k", [1, 2, 3, 5, 12])
def test_top_indices_best_first_ties_to_smaller_index(k):
    rng = np.random.default_rng(k)
    score = rng.integers(0, 6, 40).astype(np.float32)  # many ties
    score[rng.integers(0, 40, 5)] = -np.inf
    expect = np.lexsort((np.arange(40), -score))[:k]
    np.testing.assert_array_equal(evolve._top_indices(jnp.asarray(score), k), expect)


def test_run_equals_steps_with_fold_in(search):
    key = jax.random.key(12)
    k_init, k_gen = jax.random.split(key)
    state = search.init(k_init)
    for g in range(3):  # 3 generations: the program test_jit_equals_eager compiled
        state = search.step(jax.random.fold_in(k_gen, g), state)
    run = search.run(key, 3).state
    # same genomes bit for bit; XLA may compile the fitness' sum differently inside the loop
    for name in ("population", "feasible", "best_genome", "generation", "evaluations"):
        np.testing.assert_array_equal(getattr(run, name), getattr(state, name))
    close((run.fitness, run.best_fitness), (state.fitness, state.best_fitness))


def test_cpu_and_other_platform_variants_agree():
    """The GPU/TPU code paths (no CPU-only materialisation; binary-search compaction) give the
    same genomes bit for bit (fitness values up to rounding: the fitness fuses differently);
    checked here on the CPU."""
    def fitness(x):  # about half of the offspring are infeasible
        return -jnp.sum((x - TARGET) ** 2), x[0, 1] > 0.0

    runs = {}
    for branch in ("cpu", "default"):
        with evolve._platform_forms(branch):  # the forms are chosen when run is traced
            s = GeneticSearch(fitness, LO, HI, population_size=48, mutation_rate=0.3)
            runs[branch] = s.run(jax.random.key(2), 40)
    assert_same_run(runs["cpu"], runs["default"])
    assert bool(runs["cpu"].best_feasible)


@pytest.mark.parametrize("backend, per_device, expect", [
    ("cpu", 1, 1), ("cpu", 8, 8), ("cpu", 9, 5), ("cpu", 56, 8), ("cpu", 1024, 8),
    ("gpu", 100, 100), ("gpu", 176, 88), ("gpu", 1024, 128), ("gpu", 4096, 128),
    ("gpu", 129, 65),
])
def test_auto_chunk_size(backend, per_device, expect):
    """'auto': <= 8 searches on a CPU, <= 51 200 members (128 searches of 400) on a GPU,
    balanced chunks (176 = 2 x 88, not 128 + 48 padded to 256)."""
    from jaxgrasp.evolve import auto_chunk_size

    s = GeneticSearch(lambda g: jnp.sum(g), jnp.zeros(3), jnp.ones(3), population_size=400)
    got = auto_chunk_size(s, per_device, backend=backend)
    assert got == expect
    assert -(-per_device // got) * got - per_device < -(-per_device // got)  # padding < chunks


def test_bound_fitness_args_equal_passed_args():
    """Data bound with ``fitness_args`` gives the run, init and step of the same data passed
    per call (it is an argument of the same compiled programs)."""
    bound = GeneticSearch(shifted_sphere, LO, HI, population_size=32, fitness_args=(TARGET,))
    plain = GeneticSearch(shifted_sphere, LO, HI, population_size=32)
    key = jax.random.key(3)
    assert_same_run(bound.run(key, 15), plain.run(key, 15, TARGET))
    assert tree_equal(bound.init(key), plain.init(key, TARGET))
    state = plain.init(key, TARGET)
    assert tree_equal(bound.step(key, state), plain.step(key, state, TARGET))
    other = TARGET + 1.0  # a call's own data wins over the bound data
    assert_same_run(bound.run(key, 5, other), plain.run(key, 5, other))
    lowered = bound.lower_init(key)
    assert tree_equal(lowered.compile()(key, TARGET), plain.init(key, TARGET))


def test_run_batch_passes_the_bound_fitness_args():
    bound = GeneticSearch(shifted_sphere, LO, HI, population_size=16, fitness_args=(TARGET,))
    keys = jax.random.split(jax.random.key(5), 3)
    a = run_batch(bound, keys, num_generations=6)
    b = run_batch(bound, keys, TARGET, num_generations=6, in_axes=None)
    assert tree_equal(a.state, b.state)
