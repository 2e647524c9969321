"""jaxgrasp.candidates: the engine's ranking, and distinct top-k against a brute-force check."""

import itertools

import numpy as np
import pytest

from jaxgrasp.candidates import distinct_top_k, grasp_distance, ranking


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
