"""Distinct candidate grasps from the genomes a search ends with.

A search's final population (and, with restarts, the final populations of every restart) holds
many good grasps, most of them near copies of the best.  :func:`distinct_top_k` picks the best
``k`` that differ from each other by more than ``min_distance``: the genomes are ranked as the
engine ranks (feasible first, then by fitness) and taken greedily, each one only when it is
farther than ``min_distance`` from every one already taken.

The distance between two grasps (:func:`grasp_distance`) is the largest difference of any one
searched gene measured in that gene's unit: a joint angle in radians, and (with a free wrist)
the palm position in inches divided by ``length_scale`` and the palm orientation as the angle
of the rotation between the two (rad).  One number with one meaning: "some joint, or the palm,
is at least this far apart".
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["grasp_distance", "distinct_top_k", "ranking"]


def ranking(fitness, feasible, maximize: bool = True) -> np.ndarray:
    """``[N]`` indices, best first: feasible before infeasible, then by fitness (NaN last),
    ties to the lower index (a stable sort), as the engine ranks."""
    f = np.asarray(fitness, np.float64).reshape(-1)
    ok = np.asarray(feasible, bool).reshape(-1) & np.isfinite(f)
    key = np.where(np.isfinite(f), -f if maximize else f, np.inf)
    return np.lexsort((key, ~ok))


def grasp_distance(a, b, angle_genes: Sequence[int] | slice | None = None) -> np.ndarray:
    """The largest per-gene difference between genomes ``a [..., D]`` and ``b [..., D]``
    (flat; radians for joint angles) over ``angle_genes`` (default all): ``[...]``."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = np.abs(a - b)
    if angle_genes is not None:
        d = d[..., angle_genes]
    return d.max(axis=-1) if d.shape[-1] else np.zeros(d.shape[:-1])


def distinct_top_k(genomes, fitness, feasible, k: int, min_distance: float = 0.2,
                   distance=grasp_distance, maximize: bool = True,
                   feasible_only: bool = True) -> np.ndarray:
    """Indices of the best ``k`` genomes that differ pairwise by more than ``min_distance``.

    Args:
        genomes: ``[N, D]`` flat genomes (e.g. every restart's final population, stacked).
        fitness: ``[N]`` their fitness; ``feasible``: ``[N]`` bool.
        k: how many to return at most (>= 1).
        min_distance: the smallest distance between two candidates (the unit of
            ``distance``; :func:`grasp_distance`: rad).
        distance: ``distance(genomes [M, D], genome [D]) -> [M]``.
        feasible_only: leave out infeasible genomes (default).

    Returns:
        ``[k' <= k]`` int indices into ``genomes``, best first.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    g = np.asarray(genomes, np.float64)
    g = g.reshape(g.shape[0], -1)
    order = ranking(fitness, feasible, maximize)
    if feasible_only:
        ok = np.asarray(feasible, bool).reshape(-1) & np.isfinite(
            np.asarray(fitness, np.float64).reshape(-1))
        order = order[ok[order]]
    chosen: list[int] = []
    for i in order:
        if chosen and np.min(distance(g[chosen], g[i])) <= min_distance:
            continue
        chosen.append(int(i))
        if len(chosen) == k:
            break
    return np.asarray(chosen, dtype=np.int64)
