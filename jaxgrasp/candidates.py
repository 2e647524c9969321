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

A search's population converges: at the end most of its members are copies of one grasp.
:class:`Archive` keeps the distinct good grasps it passed on the way: after every chunk of
generations, :func:`archive_update` merges the population into the archive and keeps the best
``capacity`` members that differ pairwise by more than ``min_distance`` (the same greedy rule
as :func:`distinct_top_k`), so the candidates come from the whole run, not only its end.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

__all__ = ["Archive", "archive_update", "empty_archive", "grasp_distance", "distinct_top_k",
           "ranking"]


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


class Archive(NamedTuple):
    """Distinct good genomes met during a search (host arrays, ``M <= capacity``)."""

    genomes: np.ndarray  # [M, D] flat genomes
    fitness: np.ndarray  # [M]
    feasible: np.ndarray  # [M] bool


def empty_archive(num_genes: int) -> Archive:
    """An archive with no members, for genomes of ``num_genes`` genes."""
    return Archive(np.zeros((0, num_genes)), np.zeros(0), np.zeros(0, bool))


def archive_update(archive: Archive, genomes, fitness, feasible, capacity: int,
                   min_distance: float = 0.2, maximize: bool = True) -> Archive:
    """The best ``capacity`` feasible members of ``archive`` and ``genomes [N, D]`` (with
    ``fitness [N]``, ``feasible [N]``) that differ pairwise by more than ``min_distance``
    (:func:`distinct_top_k`); the archive's members come first, so ties keep the older one."""
    d = archive.genomes.shape[-1]
    g = np.concatenate([archive.genomes, np.asarray(genomes, np.float64).reshape(-1, d)])
    f = np.concatenate([archive.fitness, np.asarray(fitness, np.float64).reshape(-1)])
    ok = np.concatenate([archive.feasible, np.asarray(feasible, bool).reshape(-1)])
    keep = distinct_top_k(g, f, ok, capacity, min_distance, maximize=maximize)
    return Archive(g[keep], f[keep], ok[keep])
