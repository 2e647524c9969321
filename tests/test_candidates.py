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
    ranking,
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
        assert isinstance(c["physics"]["success"], bool) and "directions" in c["physics"]
        assert np.isfinite(c["fitness"]) and c["joints"]
    joints = np.array([[v for v in c["joints"].values()] for c in cands])
    for i, j in itertools.combinations(range(len(cands)), 2):
        d = np.abs(joints[i] - joints[j]).max()
        if wrist == "free":  # the wrist genes: position (in) and rotation vector (rad)
            w = [np.r_[cands[n]["wrist"]["position"], cands[n]["wrist"]["rotvec"]]
                 for n in (i, j)]
            d = max(d, np.abs(w[0] - w[1]).max())
        assert d > 0.2 - 1e-5
    held = [c["physics"]["success"] for c in cands]
    assert r["best_candidate"] == (held.index(True) if any(held) else 0)
    assert r["candidates_holding"] == sum(held)
    archive = load_archive(str(out))
    assert archive is not None and 1 <= len(archive.fitness) <= 16
    if importlib.util.find_spec("plotly"):
        assert f"{len(cands)} candidates" in (out / "preview.html").read_text()
