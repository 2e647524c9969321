"""jaxgrasp.candidates: the engine's ranking, and distinct top-k against a brute-force check."""

import importlib.util
import itertools

import numpy as np
import pytest

from jaxgrasp.candidates import (
    archive_update,
    distinct_top_k,
    empty_archive,
    grasp_distance,
    grasp_distances,
    layout_distance,
    layout_distances,
    ranking,
    touches,
)


def test_ranking_is_feasible_first_then_fitness_then_index():
    fit = np.array([1.0, 5.0, np.nan, 5.0, 3.0])
    feas = np.array([True, False, True, True, True])
    assert ranking(fit, feas).tolist() == [3, 4, 0, 1, 2]
    assert ranking(fit, feas, maximize=False).tolist() == [0, 4, 3, 1, 2]


@pytest.mark.parametrize("seed", range(5))
def test_distinct_top_k_is_the_greedy_choice_and_pairwise_distinct(seed):
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(60, 9)) * 0.3
    g[10:20] = g[0] + 0.01 * rng.normal(size=(10, 9))  # near copies of genome 0
    g[30:40] = g[rng.integers(0, 60, 10)]  # exact copies of others, better or worse
    fit = rng.normal(size=60)
    fit[0] = 10.0
    feas = rng.random(60) > 0.2
    feas[0] = True
    idx = distinct_top_k(g, fit, feas, k=8, min_distance=0.25)
    assert idx[0] == 0 and len(idx) <= 8 and np.all(feas[idx])
    for i, j in itertools.combinations(idx, 2):
        assert np.abs(g[i] - g[j]).max() > 0.25
    # the greedy rule, written out: walk the ranking, keep what is far from all kept
    kept = []
    for i in ranking(fit, feas):
        if not feas[i]:
            continue
        if all(np.abs(g[i] - g[j]).max() > 0.25 for j in kept):
            kept.append(i)
        if len(kept) == 8:
            break
    assert idx.tolist() == kept


@pytest.mark.parametrize("fingers", [2, 3, 5])
def test_layout_distance_to_one_row_is_the_broadcast_form(fingers):
    """Against one row (the greedy choice's call) the distance compares that row's counted
    fingers only; it equals the general form's value."""
    rng = np.random.default_rng(fingers)
    n = 80
    touch = rng.random((n, fingers, 1)) < 0.4
    touch[:5] = False  # rows touching nothing
    lay = np.concatenate([touch, rng.normal(size=(n, fingers, 3))], -1).reshape(n, -1)
    for b in lay[:20]:
        np.testing.assert_array_equal(layout_distance(lay, b), layout_distance(lay, b[None]))


def _random_layouts(rng, n, fingers, touch_rate, decimals):
    touch = (rng.random((n, fingers, 1)) < touch_rate).astype(float)
    tips = np.round(rng.normal(size=(n, fingers, 3)), decimals)  # rounding: ties and copies
    return np.concatenate([touch, tips], -1).reshape(n, -1)


@pytest.mark.parametrize("block", [1 << 22, 7])
@pytest.mark.parametrize("fingers", [2, 4])
def test_distance_matrices_are_the_broadcast_forms(fingers, block, monkeypatch):
    """The matrix forms (also when cut into blocks of rows) give the broadcast numbers."""
    import jaxgrasp.candidates as candidates

    monkeypatch.setattr(candidates, "_BLOCK", block)
    rng = np.random.default_rng(fingers)
    a, b = (_random_layouts(rng, n, fingers, 0.5, 1) for n in (40, 30))
    np.testing.assert_array_equal(layout_distances(a, b), layout_distance(a[:, None], b[None]))
    assert layout_distances(a[:0], b).shape == (0, 30)
    g, h = rng.normal(size=(40, 6)), rng.normal(size=(30, 6))
    np.testing.assert_array_equal(grasp_distances(g, h), grasp_distance(g[:, None], h[None]))


@pytest.mark.parametrize("seed", range(4))
def test_archive_merge_is_the_plain_greedy_choice(seed):
    """Merging into an archive (whose members differ pairwise, so only the new rows are
    compared) chooses what the plain greedy scan over all rows chooses: with ties, exact
    copies of members, rows refused by ``admit`` and a distance of 0; layouts and genes."""
    rng = np.random.default_rng(seed)
    fingers = 2 + seed
    for distance, admit in ((layout_distance, touches), (layout_distance, None),
                            (grasp_distance, None)):
        for min_distance in (0.0, 0.3, 1.0):
            archive = empty_archive(4 * fingers)
            for _ in range(4):
                g = _random_layouts(rng, int(rng.integers(1, 60)), fingers, 0.6, 1)
                if len(archive.fitness):
                    g = np.concatenate([g, archive.genomes[: len(archive.fitness) // 2 + 1]])
                f, ok = np.round(rng.normal(size=len(g)), 1), rng.random(len(g)) > 0.2
                merged = archive_update(archive, g, f, ok, 12, min_distance, distance=distance,
                                        admit=admit)
                all_g = np.concatenate([archive.genomes, g])
                all_ok = np.concatenate([archive.feasible, ok])
                if admit is not None:
                    all_ok &= admit(all_g)
                plain = distinct_top_k(all_g, np.concatenate([archive.fitness, f]), all_ok, 12,
                                       min_distance, distance=distance)
                np.testing.assert_array_equal(merged.genomes, all_g[plain])
                archive = merged


def test_distance_over_chosen_genes_and_bad_k():
    a, b = np.zeros(4), np.array([0.1, 0.5, 0.0, 2.0])
    assert grasp_distance(a, b) == 2.0
    assert grasp_distance(a, b, slice(0, 3)) == 0.5
    with pytest.raises(ValueError, match="k must be >= 1"):
        distinct_top_k(np.zeros((3, 2)), np.zeros(3), np.ones(3, bool), 0)


def test_archive_keeps_the_best_distinct_members_and_older_ties():
    rng = np.random.default_rng(0)
    archive = empty_archive(3)
    seen_g, seen_f, seen_ok = [], [], []
    for _ in range(5):  # five "chunks"
        g = rng.normal(size=(40, 3))
        f = rng.normal(size=40)
        ok = rng.random(40) > 0.3
        archive = archive_update(archive, g, f, ok, capacity=6, min_distance=0.5)
        seen_g.append(g), seen_f.append(f), seen_ok.append(ok)
        assert len(archive.fitness) <= 6 and np.all(archive.feasible)
        for i, j in itertools.combinations(range(len(archive.fitness)), 2):
            assert np.abs(archive.genomes[i] - archive.genomes[j]).max() > 0.5
    # the best feasible genome ever seen is kept
    f_all, ok_all = np.concatenate(seen_f), np.concatenate(seen_ok)
    assert archive.fitness[0] == f_all[ok_all].max()
    # a tie keeps the member already in the archive
    a = archive_update(empty_archive(2), [[0.0, 0.0]], [1.0], [True], 4)
    b = archive_update(a, [[0.05, 0.0]], [1.0], [True], 4)
    np.testing.assert_array_equal(b.genomes, [[0.0, 0.0]])


def _layout(touch, tips):
    return np.concatenate([np.asarray(touch, float)[:, None], np.asarray(tips, float)],
                          axis=1).ravel()


def test_layout_distance_counts_only_touching_fingers():
    tips = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    moved = tips + np.array([[0.3, 0.0, 0.0], [0.0, 0.1, 0.0], [5.0, 0.0, 0.0]])
    a = _layout([1, 1, 0], tips)
    # the idle third finger moved 5 in: not counted; the first moved 0.3 in
    assert layout_distance(a, _layout([1, 1, 0], moved)) == pytest.approx(0.3)
    assert layout_distance(a, _layout([1, 0, 0], tips)) == np.inf  # other fingers touch
    assert layout_distance(_layout([0, 0, 0], tips), _layout([0, 0, 0], moved)) == 5.0
    # rows against one layout, as distinct_top_k calls it
    rows = np.stack([a, _layout([1, 1, 0], moved), _layout([0, 1, 0], tips)])
    np.testing.assert_allclose(layout_distance(rows, a), [0.0, 0.3, np.inf])


def test_archive_admits_only_grasps_that_touch():
    """``admit=touches``: a grasp with no fingertip touching never enters the archive, even
    when it ranks first; one touching fingertip is enough."""
    rng = np.random.default_rng(1)
    tips = rng.normal(size=(3, 3))
    touch = [[0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 1, 1], [0, 1, 1]]
    layouts = np.stack([_layout(t, tips + k) for k, t in enumerate(touch)])
    np.testing.assert_array_equal(touches(layouts), [False, True, False, True, True])
    assert touches(layouts.reshape(5, 1, 12)).shape == (5, 1)
    genomes = rng.normal(size=(5, 9))
    describe = lambda g: layouts[[int(np.flatnonzero((genomes == row).all(1))[0])  # noqa: E731
                                  for row in g]]
    a = archive_update(empty_archive(9), genomes, np.arange(5.0)[::-1], np.ones(5, bool), 5,
                       0.2, describe=describe, distance=layout_distance, admit=touches)
    np.testing.assert_array_equal(a.genomes, genomes[[1, 3, 4]])
    # the refused members stay out when the archive is merged again
    b = archive_update(a, genomes, np.arange(5.0)[::-1], np.ones(5, bool), 5, 0.2,
                       describe=describe, distance=layout_distance, admit=touches)
    np.testing.assert_array_equal(b.genomes, genomes[[1, 3, 4]])


def test_distinct_top_k_over_layouts_keeps_one_of_grasps_that_differ_in_an_idle_finger():
    rng = np.random.default_rng(0)
    tips = rng.normal(size=(3, 3))
    layouts = np.stack([_layout([1, 1, 0], tips + [[0, 0, 0], [0, 0, 0], [k, 0, 0]])
                        for k in range(5)] + [_layout([1, 1, 1], tips)])
    genomes = rng.normal(size=(6, 9))
    idx = distinct_top_k(genomes, np.arange(6.0)[::-1], np.ones(6, bool), 6, 0.2,
                         distance=layout_distance, descriptors=layouts)
    assert idx.tolist() == [0, 5]
    a = archive_update(empty_archive(9), genomes, np.arange(6.0)[::-1], np.ones(6, bool), 6,
                       0.2, describe=lambda g: layouts[[int(np.flatnonzero(
                           (genomes == row).all(1))[0]) for row in g]], distance=layout_distance)
    np.testing.assert_array_equal(a.genomes, genomes[[0, 5]])


def test_contact_layout_against_float64():
    """``GraspProblem.contact_layout``: the fingertips in the box's frame and whether each
    sphere touches the box, against a float64 computation from the same kinematics."""
    import jax
    import jax.numpy as jnp

    from jaxgrasp import GraspProblem
    from jaxgrasp.config import euler_to_matrix
    from jaxgrasp.kinematics import forward_kinematics
    from jaxgrasp.objects import Box

    rot = euler_to_matrix([20.0, -35.0, 50.0])
    box = Box([1.0, 2.0, 1.5], position=[0.1, -0.2, 2.8], rotation=rot)
    problem = GraspProblem(obj=box)
    rng = np.random.default_rng(1)
    lo, hi = np.asarray(problem.hand.lower), np.asarray(problem.hand.upper)
    q = (lo + (hi - lo) * rng.random((64, *lo.shape))).astype(np.float32)
    layouts = np.asarray(jax.jit(jax.vmap(problem.contact_layout))(jnp.asarray(q)))
    radius = np.asarray(problem.hand.fingertip_radius, np.float64)
    touched = 0
    for qi, lay in zip(q, layouts):
        tips = np.asarray(forward_kinematics(problem.hand, qi).fingertips, np.float64)
        local = (tips - np.asarray(box.position, np.float64)) @ rot
        np.testing.assert_allclose(lay[:, 1:], local, atol=1e-5)
        outside = np.maximum(np.abs(local) - np.asarray([0.5, 1.0, 0.75]), 0.0)
        inside = np.min(np.asarray([0.5, 1.0, 0.75]) - np.abs(local), axis=-1)
        sd = np.where(np.any(outside > 0, -1), np.linalg.norm(outside, axis=-1), -inside)
        clear = np.abs(sd - radius) > 1e-4  # away from the touch threshold
        np.testing.assert_array_equal((lay[:, 0] > 0.5)[clear], (sd <= radius)[clear])
        touched += int(np.sum(lay[:, 0] > 0.5))
    assert touched > 0
    # the search's host-side batch (rows padded to a power of two) gives the same layouts
    search = problem.search(population_size=8, generations=2)
    flat = q.reshape(len(q), -1)
    np.testing.assert_allclose(search.contact_layouts(flat[:5]), layouts[:5].reshape(5, -1),
                               atol=1e-6)
    assert search.contact_layouts(flat[:0]).shape == (0, 4 * layouts.shape[1])


def _archive_search():
    """The archive tests' search, built anew each time: the same problem and schedule (25
    generations), so the three tests' chunk programs (calls of 5 generations) are the same
    programs, compiled once (the test run's persistent XLA cache) instead of once a test."""
    from jaxgrasp import GraspProblem
    from jaxgrasp.objects import Box

    return GraspProblem(obj=Box([1.0, 1.0, 3.0], position=[0.0, 0.0, 3.75])).search(
        population_size=16, generations=25)


def test_archive_merges_every_few_generations_whatever_the_chunk(monkeypatch):
    """``run_archived`` merges the population at generation 0, every ``every`` generations and
    at the end (``archive_due``), and gives the same archive and final state for any chunk."""
    import jax

    from jaxgrasp import search as search_mod
    from jaxgrasp.search import archive_due, run_archived

    assert [g for g in range(26) if archive_due(g, 25, every=10)] == [0, 10, 20, 25]
    search = _archive_search()
    merged = []
    real = search_mod.archive_state

    def counted(search, archive, state, *args, **kwargs):
        merged.append(int(state.generation))
        return real(search, archive, state, *args, **kwargs)

    monkeypatch.setattr(search_mod, "archive_state", counted)
    runs = []
    for chunk in (25, 4):
        merged.clear()
        state, archive = run_archived(search, jax.random.key(3), chunk, 4, every=10)
        assert merged == [0, 10, 20, 25], chunk
        runs.append((np.asarray(state.population), archive))
    for population, archive in runs[1:]:
        np.testing.assert_array_equal(population, runs[0][0])
        for a, b in zip(archive, runs[0][1], strict=True):
            np.testing.assert_array_equal(a, b)


def test_archive_resumed_from_a_checkpoint_is_the_uninterrupted_one(tmp_path):
    """``run_chunks_archived`` stopped after a few calls, its state and archive kept in a
    checkpoint (the archive with its members' contact layouts) and continued from there: the
    same final state and archive as the run that was never stopped."""
    import itertools

    import jax

    from jaxgrasp.config import resolve
    from jaxgrasp.evolve import load_state
    from jaxgrasp.outputs import load_archive, save_checkpoint
    from jaxgrasp.search import run_chunks_archived

    search = _archive_search()  # 25 generations, calls of gcd(10, 5) = 5
    key = jax.random.key(5)
    whole = list(run_chunks_archived(search, key, 10, 3, every=5))[-1]
    state, _, archive = list(itertools.islice(run_chunks_archived(search, key, 10, 3, every=5),
                                              3))[-1]
    assert int(state.generation) == 10 and archive.descriptors.shape == (len(archive.fitness), 12)
    save_checkpoint(str(tmp_path), resolve(), state, {"best": []}, 0.0, archive)
    kept = load_archive(str(tmp_path))
    resumed = list(run_chunks_archived(search, key, 10, 3, state=load_state(
        str(tmp_path / "checkpoint.npz")), archive=kept, every=5))
    assert [int(s.generation) for s, _, _ in resumed] == [15, 20, 25]
    final_state, _, final_archive = resumed[-1]
    np.testing.assert_array_equal(final_state.population, whole[0].population)
    for a, b in zip(final_archive, whole[2], strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("k", [0, 3])
def test_an_interrupt_while_dispatching_comes_after_the_finished_state(monkeypatch, k):
    """A ``KeyboardInterrupt`` raised while the third call is dispatched: the state the
    second call finished (and, with an archive, that archive after merging it) is still
    handed out, then the interrupt is raised; so a checkpoint of what was handed out loses
    no finished call."""
    import jax

    from jaxgrasp import search as search_module
    from jaxgrasp.search import run_chunks_archived

    search = _archive_search()  # 25 generations, calls of 5 (the other archive tests' programs)
    key = jax.random.key(5)
    whole = list(run_chunks_archived(search, key, 5, k, every=5))
    programs = search_module._chunk_programs

    def flaky(*args, **kw):
        start, advance = programs(*args, **kw)
        calls = {"n": 0}

        def interrupted(state, n):
            calls["n"] += 1
            if calls["n"] == 3:
                raise KeyboardInterrupt
            return advance(state, n)
        return start, interrupted

    monkeypatch.setattr(search_module, "_chunk_programs", flaky)
    got = []
    with pytest.raises(KeyboardInterrupt):
        for item in run_chunks_archived(search, key, 5, k, every=5):
            got.append(item)
    assert len(got) == 3  # the initial state and the two finished calls
    assert [int(s.generation) for s, _, _ in got] == [0, 5, 10]
    state, _, archive = got[-1]
    np.testing.assert_array_equal(state.population, whole[2][0].population)
    if k:
        for a, b in zip(archive, whole[2][2], strict=True):
            np.testing.assert_array_equal(a, b)


def test_a_second_seed_reuses_the_compiled_programs():
    """``run_archived`` twice on one search with two keys: the second run compiles nothing
    (the search keeps its chunk programs) and equals the run of a freshly built search."""
    import jax
    import jax.monitoring

    from jaxgrasp.search import run_archived

    make = _archive_search
    search = make()
    run_archived(search, jax.random.key(0), 5, 3)
    compiled = []  # JAX's tracing, lowering and compiling events
    listen = lambda event, *_, **__: compiled.append(event)  # noqa: E731
    jax.monitoring.register_event_time_span_listener(listen)
    try:
        state, archive = run_archived(search, jax.random.key(1), 5, 3)
    finally:
        jax.monitoring.unregister_event_time_span_listener(listen)
    assert not [e for e in compiled if e.startswith("/jax/core/compile/")], compiled
    fresh_state, fresh_archive = run_archived(make(), jax.random.key(1), 5, 3)
    np.testing.assert_array_equal(state.population, fresh_state.population)
    for a, b in zip(archive, fresh_archive, strict=True):
        np.testing.assert_array_equal(a, b)


CLI_TINY = ["--preset", "small", "--population", "24", "--generations", "8", "--chunk", "4",
            "--no-progress", "--no-plots", "--compile-threads", "0"]


@pytest.mark.parametrize("wrist", [pytest.param("fixed", marks=pytest.mark.slow), "free"])
def test_cli_candidates_are_distinct_validated_and_previewed(wrist, tmp_path):
    """``--candidates K``: K distinct grasps from the archive and the final population, each
    with its hold-test verdict; the best one reported is the first that holds; the archive is
    in the checkpoint; preview.html lists them."""
    import json

    from jaxgrasp import run as cli
    from jaxgrasp.outputs import load_archive

    pytest.importorskip("mujoco")
    out = tmp_path / "out"
    assert cli.main([*CLI_TINY, "--wrist", wrist, "--candidates", "4", "--out", str(out)]) == 0
    r = json.loads((out / "result.json").read_text())
    cands = r["candidates"]
    assert 1 <= len(cands) <= 4 and [c["rank"] for c in cands] == list(range(len(cands)))
    for c in cands:
        assert any(c["touching"])  # a grasp that touches nothing is no candidate
        assert isinstance(c["physics"]["success"], bool) and "directions" in c["physics"]
        assert np.isfinite(c["fitness"]) and c["joints"]
    layouts = [_layout(c["touching"], c["fingertips_in_object"]) for c in cands]
    for i, j in itertools.combinations(range(len(cands)), 2):
        assert layout_distance(layouts[i], layouts[j]) > 0.2 - 1e-5
    held = [c["physics"]["success"] for c in cands]
    assert r["best_candidate"] == (held.index(True) if any(held) else 0)
    assert r["candidates_holding"] == sum(held)
    archive = load_archive(str(out))
    assert archive is not None and 1 <= len(archive.fitness) <= 16
    if importlib.util.find_spec("plotly"):
        assert f"{len(cands)} candidates" in (out / "preview.html").read_text()


def test_cli_candidates_of_an_object_out_of_reach(tmp_path, capsys):
    """An object no fingertip can reach: no candidate (none touches), a result that says so,
    the search's best reported, no preview; not a crash."""
    import json

    from jaxgrasp import run as cli

    pytest.importorskip("mujoco")
    out = tmp_path / "out"
    assert cli.main([*CLI_TINY, "--position", "0", "0", "40", "--candidates", "4",
                     "--out", str(out)]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["candidates"] == [] and r["candidates_holding"] == 0
    assert r["best_candidate"] is None and r["quality"]["fingers_touching"] == 0
    printed = capsys.readouterr().out
    assert "candidates: no grasp of the search touches the object" in printed
    assert "no fingertip touches the object: no grasp was found" in printed
    assert not (out / "preview.html").exists()
