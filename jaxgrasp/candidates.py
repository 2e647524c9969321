"""Distinct candidate grasps from the genomes a search ends with.

A search's final population (and, with restarts, the final populations of every restart) holds
many good grasps, most of them near copies of the best.  :func:`distinct_top_k` picks the best
``k`` that differ from each other by more than ``min_distance``: the genomes are ranked as the
engine ranks (feasible first, then by fitness) and taken greedily, each one only when it is
farther than ``min_distance`` from every one already taken.

Two distances:

* :func:`layout_distance`, what the search's candidates use (:mod:`jaxgrasp.search`): two
  grasps differ where they touch the object. Their contact layouts
  (:meth:`GraspProblem.contact_layout <jaxgrasp.problem.GraspProblem.contact_layout>`: which
  fingertips touch, and where each fingertip is in the object's frame) are infinitely far
  apart when different fingers touch, else as far apart as the largest displacement of a
  touching fingertip (in).  A finger that touches in neither grasp does not count: grasps
  that differ only in an idle finger's joints hold or slip alike in physics.
* :func:`grasp_distance`, over the genes themselves: the largest difference of any one gene.

A search's population converges: at the end most of its members are copies of one grasp.
:class:`Archive` keeps the distinct good grasps it passed on the way: every few generations
(:data:`jaxgrasp.search.ARCHIVE_EVERY`), :func:`archive_update` merges the population into
the archive and keeps the best ``capacity`` members that differ pairwise by more than
``min_distance`` (the same greedy rule as :func:`distinct_top_k`), so the candidates come
from the whole run, not only its end.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

__all__ = ["Archive", "archive_update", "empty_archive", "grasp_distance", "distinct_top_k",
           "layout_distance", "ranking", "touches"]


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


def layout_distance(a, b) -> np.ndarray:
    """The distance between contact layouts ``a [..., 4 F]`` and ``b [..., 4 F]`` (flat
    :meth:`~jaxgrasp.problem.GraspProblem.contact_layout`: per finger touching 0/1, then the
    fingertip centre, in): ``inf`` where different fingers touch, else the largest
    fingertip displacement among the touching ones (every finger's when none touches), in.
    ``[...]``."""
    a, b = _per_finger(a), _per_finger(b)
    touch_a, touch_b = a[..., 0] > 0.5, b[..., 0] > 0.5
    if b.ndim == 2:  # one row b (the greedy choice's call): only its counted fingers
        cols = np.flatnonzero(touch_b) if touch_b.any() else np.arange(len(touch_b))
        move2 = np.sum((a[..., cols, 1:] - b[cols, 1:]) ** 2, axis=-1)
        return np.where(np.any(touch_a != touch_b, axis=-1), np.inf,
                        np.sqrt(np.max(move2, axis=-1)))
    move = np.sqrt(np.sum((a[..., 1:] - b[..., 1:]) ** 2, axis=-1))   # [..., F]
    counted = touch_a | touch_b
    counted = counted | ~np.any(counted, axis=-1, keepdims=True)
    d = np.max(np.where(counted, move, 0.0), axis=-1)
    return np.where(np.any(touch_a != touch_b, axis=-1), np.inf, d)


def touches(layouts) -> np.ndarray:
    """``[...]`` whether any fingertip touches in flat contact layouts ``[..., 4 F]``
    (:func:`layout_distance`'s descriptors)."""
    return np.any(_per_finger(layouts)[..., 0] > 0.5, axis=-1)


def _per_finger(layouts) -> np.ndarray:
    """Flat contact layouts ``[..., 4 F]`` as ``[..., F, 4]`` (float64)."""
    a = np.asarray(layouts, np.float64)
    return a.reshape(*a.shape[:-1], -1, 4)


def distinct_top_k(genomes, fitness, feasible, k: int, min_distance: float = 0.2,
                   distance=grasp_distance, maximize: bool = True,
                   feasible_only: bool = True, descriptors=None) -> np.ndarray:
    """Indices of the best ``k`` genomes that differ pairwise by more than ``min_distance``.

    Args:
        genomes: ``[N, D]`` flat genomes (e.g. every restart's final population, stacked).
        fitness: ``[N]`` their fitness; ``feasible``: ``[N]`` bool.
        k: how many to return at most (>= 1).
        min_distance: the smallest distance between two candidates (the unit of
            ``distance``; :func:`grasp_distance`: rad).
        distance: ``distance(rows [M, E], row [E]) -> [M]`` over the rows of
            ``descriptors``, symmetric.
        feasible_only: leave out infeasible genomes (default).
        descriptors: ``[N, E]`` what ``distance`` compares (default the genomes; e.g. the
            contact layouts, with :func:`layout_distance`).

    Returns:
        ``[k' <= k]`` int indices into ``genomes``, best first.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    g = np.asarray(genomes if descriptors is None else descriptors, np.float64)
    g = g.reshape(g.shape[0], -1)
    order = ranking(fitness, feasible, maximize)
    if feasible_only:
        ok = np.asarray(feasible, bool).reshape(-1) & np.isfinite(
            np.asarray(fitness, np.float64).reshape(-1))
        order = order[ok[order]]
    if min_distance >= 0 and np.all(np.isfinite(g[order])):
        # an exact copy of a better-ranked row is near whatever that row is near, and near
        # that row itself: only the first of equal rows can be chosen
        first = np.unique(g[order], axis=0, return_index=True)[1]
        order = order[np.sort(first)]
    rows = g[order]
    chosen: list[int] = []
    near = np.zeros(len(order), bool)  # within min_distance of a chosen one
    for pos, i in enumerate(order):
        if near[pos]:
            continue
        chosen.append(int(i))
        if len(chosen) == k:
            break
        near |= distance(rows, rows[pos]) <= min_distance  # one distance per chosen grasp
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
                   min_distance: float = 0.2, maximize: bool = True, describe=None,
                   distance=grasp_distance, admit=None) -> Archive:
    """The best ``capacity`` feasible members of ``archive`` and ``genomes [N, D]`` (with
    ``fitness [N]``, ``feasible [N]``) that differ pairwise by more than ``min_distance``
    (:func:`distinct_top_k`, ``distance`` over ``describe(genomes [M, D]) -> [M, E]``,
    default the genomes); the archive's members come first, so ties keep the older one.
    ``admit(descriptors [M, E]) -> [M]`` bool, when given, leaves out the members it
    refuses (e.g. grasps that touch nothing)."""
    d = archive.genomes.shape[-1]
    g = np.concatenate([archive.genomes, np.asarray(genomes, np.float64).reshape(-1, d)])
    f = np.concatenate([archive.fitness, np.asarray(fitness, np.float64).reshape(-1)])
    ok = np.concatenate([archive.feasible, np.asarray(feasible, bool).reshape(-1)])
    desc = None if describe is None else describe(g)
    if admit is not None:
        ok = ok & np.asarray(admit(g if desc is None else desc), bool).reshape(-1)
    keep = distinct_top_k(g, f, ok, capacity, min_distance, distance=distance,
                          maximize=maximize, descriptors=desc)
    return Archive(g[keep], f[keep], ok[keep])
