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

Each has a matrix form over two sets of rows (:func:`layout_distances`,
:func:`grasp_distances`).

A search's population converges: at the end most of its members are copies of one grasp.
:class:`Archive` keeps the distinct good grasps it passed on the way: every few generations
(:data:`jaxgrasp.search.ARCHIVE_EVERY`), :func:`archive_update` merges the population into
the archive and keeps the best ``capacity`` members that differ pairwise by more than
``min_distance`` (the same greedy rule as :func:`distinct_top_k`), so the candidates come
from the whole run, not only its end.  The archive's members already differ pairwise, so the
merge compares only the incoming genomes with the archive and with each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

__all__ = ["Archive", "archive_update", "empty_archive", "grasp_distance", "grasp_distances",
           "distinct_top_k", "layout_distance", "layout_distances", "ranking", "touches"]

#: Elements (pairs times compared numbers) one block of a distance matrix holds at most.
_BLOCK = 1 << 22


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


def grasp_distances(a, b) -> np.ndarray:
    """``[n, m]``: :func:`grasp_distance` (over all genes) between every row of ``a [n, D]``
    and every row of ``b [m, D]``."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return _blocked(lambda x: grasp_distance(x[:, None], b[None]), a, b.size)


def _blocked(fn, a: np.ndarray, per_row: int) -> np.ndarray:
    """``fn(a[i:j])`` over blocks of rows of ``a`` (``per_row`` elements each), stacked: a
    matrix of distances in pieces of at most :data:`_BLOCK` elements."""
    step = max(1, _BLOCK // max(1, per_row))
    if len(a) <= step:
        return fn(a)
    return np.concatenate([fn(a[i:i + step]) for i in range(0, len(a), step)])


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


def layout_distances(a, b) -> np.ndarray:
    """``[n, m]``: :func:`layout_distance` between every layout of ``a [n, 4 F]`` and every
    layout of ``b [m, 4 F]`` (the same numbers). Only layouts where the same fingers touch
    are compared (the others are ``inf`` apart), group by group, over their counted
    fingers."""
    a, b = _per_finger(a), _per_finger(b)
    bit = 1 << np.arange(a.shape[-2])
    code_a, code_b = (a[..., 0] > 0.5) @ bit, (b[..., 0] > 0.5) @ bit
    out = np.full((len(a), len(b)), np.inf)
    for code in np.intersect1d(code_a, code_b):
        ia, ib = np.flatnonzero(code_a == code), np.flatnonzero(code_b == code)
        cols = np.flatnonzero(code & bit) if code else np.arange(len(bit))
        pb = b[ib][:, cols, 1:]
        out[np.ix_(ia, ib)] = np.sqrt(_blocked(lambda x, pb=pb: _largest_move2(x, pb),
                                               a[ia][:, cols, 1:], pb.size))
    return out


def _largest_move2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[n, m]`` the largest squared displacement over the fingers of ``a [n, F, 3]`` and
    ``b [m, F, 3]``."""
    return np.max(np.sum((a[:, None] - b[None]) ** 2, axis=-1), axis=-1)


def touches(layouts) -> np.ndarray:
    """``[...]`` whether any fingertip touches in flat contact layouts ``[..., 4 F]``
    (:func:`layout_distance`'s descriptors)."""
    return np.any(_per_finger(layouts)[..., 0] > 0.5, axis=-1)


def _per_finger(layouts) -> np.ndarray:
    """Flat contact layouts ``[..., 4 F]`` as ``[..., F, 4]`` (float64)."""
    a = np.asarray(layouts, np.float64)
    return a.reshape(*a.shape[:-1], a.shape[-1] // 4, 4)


def distinct_top_k(genomes, fitness, feasible, k: int, min_distance: float = 0.2,
                   distance=grasp_distance, maximize: bool = True,
                   feasible_only: bool = True, descriptors=None,
                   distinct: int = 0) -> np.ndarray:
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
        distinct: the first ``distinct`` rows already differ pairwise by more than
            ``min_distance`` (an archive's members, :func:`archive_update`): they are not
            compared with each other, and the choice is the same greedy one.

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
    if distinct and min_distance >= 0:
        return order[_greedy_past_distinct(rows, order < distinct, min_distance,
                                           distance)[:k]]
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


def _greedy_past_distinct(rows: np.ndarray, old: np.ndarray, min_distance: float,
                          distance) -> np.ndarray:
    """Positions in ``rows [M, E]`` (ranked, best first) that the greedy scan of
    :func:`distinct_top_k` chooses, where the rows marked ``old [M]`` differ pairwise by more
    than ``min_distance``: an old row is then left out only by a chosen new row ranked above
    it, so the scan steps through the new rows alone.  Distances are computed as the scan
    needs them (a new row against the old rows above it still free; a chosen row against
    the rows it may leave out), not as whole matrices: a merged population is mostly near
    a few grasps, so few rows get that far."""
    old_pos, new_pos = np.flatnonzero(old), np.flatnonzero(~old)
    old_rows, new_rows = rows[old_pos], rows[new_pos]
    near = lambda a, b: distance(a, b) <= min_distance  # noqa: E731
    above = np.searchsorted(old_pos, new_pos)  # old rows ranked above each new row
    old_free = np.ones(len(old_pos), bool)     # not near a chosen new row ranked above it
    new_near = np.zeros(len(new_pos), bool)    # near a chosen new row
    chosen = np.zeros(len(new_pos), bool)
    for j, a in enumerate(above):
        if new_near[j]:
            continue
        free = np.flatnonzero(old_free[:a])
        if len(free) and np.any(near(old_rows[free], new_rows[j])):
            continue
        chosen[j] = True
        later = np.arange(j + 1, len(new_pos))
        later = later[~new_near[later]]
        if len(later):
            new_near[later] |= near(new_rows[later], new_rows[j])
        free = np.flatnonzero(old_free[a:]) + a
        if len(free):
            old_free[free] &= ~near(old_rows[free], new_rows[j])
    return np.sort(np.concatenate([old_pos[old_free], new_pos[chosen]]))


class Archive(NamedTuple):
    """Distinct good genomes met during a search (host arrays, ``M <= capacity``)."""

    genomes: np.ndarray  # [M, D] flat genomes
    fitness: np.ndarray  # [M]
    feasible: np.ndarray  # [M] bool
    # [M, E] what the distance compares (archive_update's), kept so that a merge describes
    # only the incoming genomes; None: not kept (described again at the next merge)
    descriptors: np.ndarray | None = None


def empty_archive(num_genes: int) -> Archive:
    """An archive with no members, for genomes of ``num_genes`` genes."""
    return Archive(np.zeros((0, num_genes)), np.zeros(0), np.zeros(0, bool))


def archive_update(archive: Archive, genomes, fitness, feasible, capacity: int,
                   min_distance: float = 0.2, maximize: bool = True, describe=None,
                   distance=grasp_distance, admit=None, descriptors=None) -> Archive:
    """The best ``capacity`` feasible members of ``archive`` and ``genomes [N, D]`` (with
    ``fitness [N]``, ``feasible [N]``) that differ pairwise by more than ``min_distance``
    (:func:`distinct_top_k`, ``distance`` over ``describe(genomes [M, D]) -> [M, E]``,
    default the genomes); the archive's members come first, so
    ties keep the older one. The archive's members must differ pairwise by more than
    ``min_distance`` under ``distance``, as every archive made by :func:`empty_archive` and
    this function with the same two does. ``admit(descriptors [M, E]) -> [M]`` bool, when
    given, leaves out the members it refuses (e.g. grasps that touch nothing).
    ``descriptors``: ``describe(genomes)`` already computed (``[N, E]``); the archive keeps
    its members' descriptors, so a merge describes only what it is not given."""
    d = archive.genomes.shape[-1]
    new = np.asarray(genomes, np.float64).reshape(-1, d)
    g = np.concatenate([archive.genomes, new])
    f = np.concatenate([archive.fitness, np.asarray(fitness, np.float64).reshape(-1)])
    ok = np.concatenate([archive.feasible, np.asarray(feasible, bool).reshape(-1)])
    desc = g
    if describe is not None:
        desc = np.asarray(describe(new) if descriptors is None else descriptors, np.float64)
        if len(archive.fitness):
            old = archive.descriptors
            if old is None or len(old) != len(archive.fitness):
                old = describe(archive.genomes)
            desc = np.concatenate([np.asarray(old, np.float64), desc])
    if admit is not None:
        ok = ok & np.asarray(admit(desc), bool).reshape(-1)
    keep = distinct_top_k(g, f, ok, capacity, min_distance, distance=distance,
                          maximize=maximize, descriptors=desc,
                          distinct=len(archive.fitness))
    return Archive(g[keep], f[keep], ok[keep], desc[keep] if describe is not None else None)
