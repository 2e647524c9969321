"""A genetic search over tree genomes, written as pure JAX array operations.

The engine knows nothing about grasping. A genome is any pytree of float arrays with per-gene
bounds of the same structure. Every rank-2 leaf ``[groups, nodes]`` is a *tree* in the sense of
Fernandez & Walker (section 3.1): the root (the hand) has ``groups`` children (the fingers), each a
chain of ``nodes`` (the joints), proximal first. Leaves of any other rank (a wrist pose, say) are
extra genes hanging from the root; subtree crossover swaps each such leaf whole.

One generation (``step``), each stage one operator function of this module:

1. *Selection* (:func:`_tournament`): ``2 P`` parents by tournament (size ``tournament_size``)
   among the current population, ``P = population_size - num_elites``: the best of
   ``tournament_size`` random members (drawn with replacement; the first drawn wins ties).
2. *Crossover* (paper 3.3; :func:`_subtree_mask`, :func:`_crossover`): with probability
   ``crossover_rate`` a pair of parents exchanges, in ``crossover_groups`` randomly chosen groups
   of every tree leaf, one random node and every node distal to it (``"subtree"``); or every
   gene with probability 1/2 (``"uniform"``).
3. *Mutation* (paper 3.2; :func:`_mutate`, :func:`_into_bounds`): each gene mutates with
   probability ``mutation_rate`` (scalar or a pytree like the bounds); it gets a fresh uniform
   draw in its bounds (``"uniform"``) or a Gaussian step of ``mutation_scale`` times its bound
   range (``"gaussian"``); the scale may be an ``optax`` schedule of the generation number.
   Genes are then brought back into bounds (``"reflect"`` or ``"clip"``).
4. *Evaluation*: the ``2 P`` offspring are evaluated in one vmapped call. With
   ``keep_better_sibling`` (the paper's "the program rejects the worse tree") the better child of
   each pair survives (:func:`_better_siblings`); without it only the first child of each pair
   is made and kept.
5. *Survival* (:func:`_with_elites`, :func:`_refill`): the ``num_elites`` best of the old
   population, unchanged, plus the ``P`` surviving children form the new population. Infeasible
   genomes (``feasible`` false, or a NaN fitness) are "deleted from the population" (paper
   section 5): their slots are refilled with copies of the feasible ones, taken in turn, so they
   never survive or breed. If no genome at all is feasible, the population is kept as it is.

The initial population is drawn uniformly in the bounds; infeasible draws are redrawn up to
``init_rounds`` times. The rounds run in the generation loop, so that a whole run compiles one
copy of the fitness; each evaluates ``max(population_size, offspring)`` draws, of which the
first ``population_size`` are used.

Randomness: ``step(key, ...)`` takes two threefry words of ``key`` as the seed of a counter-based
hash (lowbias32) and draws every number of the generation from it, as one array. ``run`` uses
``fold_in(key, generation)`` as generation ``generation``'s key (the keys are made before the
loop), so a run split into chunks, or resumed from a checkpoint, gives the same result as one
uninterrupted run, and the same as calling ``step`` with those keys.

The operators are written around the way XLA compiles them; every such choice is a helper of
the section "XLA workarounds" below and is explained there, once.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = [
    "EvolutionState",
    "GeneticSearch",
    "History",
    "RunResult",
    "SearchConfig",
    "load_state",
    "run_batch",
    "save_state",
]

Array = jax.Array
PyTree = Any


# == Public types =================================================================================
class EvolutionState(NamedTuple):
    """The search state: a pytree of arrays, ``N = population_size``, ``D`` genes in all.

    ``population`` is kept flat ([N, D], in the order of ``jax.flatten_util.ravel_pytree`` of the
    bounds), elites first, otherwise unordered; ``fitness`` holds the user's values (not
    sign-flipped).
    """

    population: Array  # [N, D] float
    fitness: Array  # [N] float
    feasible: Array  # [N] bool
    best_genome: Array  # [D] best feasible genome seen so far (flat)
    best_fitness: Array  # [] its fitness
    best_feasible: Array  # [] bool, false until a feasible genome was seen
    generation: Array  # [] int32, generations completed
    evaluations: Array  # [] int32, fitness evaluations so far (initialisation rounds included)


class History(NamedTuple):
    """Per-generation statistics, each ``[num_generations]``."""

    best: Array  # best feasible fitness so far
    mean: Array  # mean fitness of the feasible members of the population
    feasible_fraction: Array  # share of the population that is feasible


class RunResult(NamedTuple):
    best_genome: PyTree  # a genome (same structure as the bounds)
    best_fitness: Array  # []
    best_feasible: Array  # [] bool
    state: EvolutionState
    history: History


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """Immutable GA settings (see the module docstring for what each one does)."""

    population_size: int = 400
    maximize: bool = True
    num_elites: int = 2
    tournament_size: int = 3
    crossover: str = "subtree"  # "subtree" | "uniform"
    crossover_rate: float = 0.9
    crossover_groups: int = 1
    keep_better_sibling: bool = True
    mutation: str = "gaussian"  # "gaussian" | "uniform"
    mutation_rate: Any = None  # scalar or pytree like the bounds; None = 1 / (number of genes)
    mutation_scale: Any = 0.1  # fraction of each gene's range; float, pytree or optax schedule
    bounds: str = "reflect"  # "reflect" | "clip"
    init_rounds: int = 10
    # generations per iteration of the compiled loop (lax.scan's unroll); the same search up
    # to float32 rounding of the fitness (XLA may fuse an unrolled body differently). It trades
    # compile time for run time (benchmarks/RESULTS.md): worth it only for a search compiled
    # once and called often.
    unroll: int = 1

    def validate(self) -> None:
        def need(ok, msg):
            if not ok:
                raise ValueError(msg)

        need(isinstance(self.population_size, int) and self.population_size >= 2,
             f"population_size must be an integer >= 2, got {self.population_size!r}")
        need(isinstance(self.num_elites, int) and 0 <= self.num_elites < self.population_size,
             f"num_elites must be in [0, population_size), got {self.num_elites!r}")
        need(isinstance(self.tournament_size, int) and self.tournament_size >= 1,
             f"tournament_size must be an integer >= 1, got {self.tournament_size!r}")
        need(self.crossover in ("subtree", "uniform"),
             f"crossover must be 'subtree' or 'uniform', got {self.crossover!r}")
        need(self.mutation in ("gaussian", "uniform"),
             f"mutation must be 'gaussian' or 'uniform', got {self.mutation!r}")
        need(self.bounds in ("reflect", "clip"),
             f"bounds must be 'reflect' or 'clip', got {self.bounds!r}")
        need(0.0 <= float(self.crossover_rate) <= 1.0,
             f"crossover_rate must be in [0, 1], got {self.crossover_rate!r}")
        need(isinstance(self.crossover_groups, int) and self.crossover_groups >= 1,
             f"crossover_groups must be an integer >= 1, got {self.crossover_groups!r}")
        need(isinstance(self.init_rounds, int) and self.init_rounds >= 0,
             f"init_rounds must be an integer >= 0, got {self.init_rounds!r}")
        need(isinstance(self.unroll, int) and self.unroll >= 1,
             f"unroll must be an integer >= 1, got {self.unroll!r}")

# == XLA workarounds ==============================================================================
# Each helper of this section computes what its plain form would (the tests compare the forms);
# it exists because of how XLA compiles the plain form, and is explained here, once. Three facts
# of XLA motivate them:
#
# * XLA:CPU fusion recomputes. XLA fuses cheap producers into every consumer, and inside a fused
#   loop it recomputes a value for every element of the consumer that reads it: the generation's
#   hash words for every gene, a tournament or a crossover mask for every gene of the pair, the
#   mutated offspring again when the surviving siblings are picked, the fitness rules in every
#   selection that reads ``feasible``. A value that ends in a reduction is never fused into its
#   consumers, so it is computed once (:func:`_materialize`).
# * Some operations are slow on XLA:CPU: sort (nothing here sorts: :func:`_top_index_list`,
#   :func:`_rank_by_comparison`, the refill compaction) and a float remainder (a libm call per
#   element: :func:`_floor_mod`). A genome's small axes as the arrays' minor dimension vectorise
#   poorly (:func:`_vmap_population_last`).
# * On a GPU, recomputation inside a kernel is nearly free and every extra kernel costs a launch,
#   so there the fused forms are cheaper: :func:`_platform_dependent` picks each helper's form by
#   platform, and the two forms give the same numbers.

_FORMS: contextvars.ContextVar[str | None] = contextvars.ContextVar("jaxgrasp_evolve_forms",
                                                                    default=None)


@contextlib.contextmanager
def _platform_forms(platform: str):
    """For tests: inside the block, programs traced use the ``"cpu"`` or the other platforms'
    (``"default"``) form of every platform-dependent helper, on any device."""
    if platform not in ("cpu", "default"):
        raise ValueError(f"platform must be 'cpu' or 'default', got {platform!r}")
    token = _FORMS.set(platform)
    try:
        yield
    finally:
        _FORMS.reset(token)


def _platform_dependent(*args, cpu: Callable, default: Callable):
    """``cpu(*args)`` on a CPU device, ``default(*args)`` elsewhere (``lax.platform_dependent``;
    :func:`_platform_forms` fixes the choice for tests)."""
    forced = _FORMS.get()
    if forced is not None:
        return (cpu if forced == "cpu" else default)(*args)
    return jax.lax.platform_dependent(*args, cpu=cpu, default=default)


def _materialize(x: Array) -> Array:
    """``x``, computed once into memory: a max over ``x`` and its type's lowest value (a
    reduction, which XLA never fuses into the consumers of ``x``)."""
    if x.dtype == jnp.bool_:
        low = False
    elif jnp.issubdtype(x.dtype, jnp.floating):
        low = -jnp.inf
    else:
        low = jnp.iinfo(x.dtype).min
    return jnp.max(jnp.stack([x, jnp.full_like(x, low)]), axis=0)


def _materialize_on_cpu(x: Array) -> Array:
    """``x``; on the CPU computed once into memory (:func:`_materialize`), elsewhere fused."""
    return _platform_dependent(x, cpu=_materialize, default=lambda x: x)


def _stored_once(values: tuple) -> tuple:
    """The fitness outputs, stored once on every platform: otherwise XLA fuses (recomputes) cheap
    elementwise fitness rules into every selection and compaction that reads ``fitness`` or
    ``feasible``, gathers included. The optimization barrier prevents that in newer jax
    versions, the reduction of :func:`_materialize` also in jax 0.10 on the CPU."""
    return tuple(map(_materialize, jax.lax.optimization_barrier(values)))


def _opaque(x: Array) -> Array:
    """``x``, behind an optimization barrier: a constant XLA cannot fold into its consumers (the
    loop's per-iteration inputs, so that every iteration runs the same compiled body)."""
    return jax.lax.optimization_barrier(x)


def _switch(pred, on_true: Callable, on_false: Callable):
    """``on_true()`` if ``pred`` else ``on_false()`` (same output types), by computing both and
    selecting: inside the loop a ``lax.cond`` compiles a generation's arithmetic differently from
    a standalone ``step``, so their genomes would not agree bit for bit."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true(), on_false())


def _vmap_population_last(fn: Callable, genomes: PyTree) -> tuple:
    """``vmap(fn)`` over ``genomes`` (leaves ``[N, ...]``), with the population axis moved last
    first: a genome's small axes (fingers, joints) would otherwise be the arrays' minor
    dimension, which XLA:CPU vectorises poorly."""
    genomes = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), genomes)
    return jax.vmap(fn, in_axes=-1)(genomes)


def _floor_mod(y: Array, period: Array) -> Array:
    """``y mod period`` by ``floor``: XLA:CPU computes a float remainder with a scalar libm call
    per element."""
    return y - period * jnp.floor(y / period)


def _first_best_select(entrants: Array, score: Array) -> Array:
    """``[..., k]`` entrants and their scores -> ``[...]`` the first best entrant, by selects
    (fused: the GPU form)."""
    w, best = entrants[..., 0], score[..., 0]
    for t in range(1, entrants.shape[-1]):
        better = score[..., t] > best
        w, best = jnp.where(better, entrants[..., t], w), jnp.maximum(best, score[..., t])
    return w


def _first_best_reduce(entrants: Array, score: Array) -> Array:
    """As :func:`_first_best_select`, by an argmax reduction (computed once: the CPU form)."""
    return jnp.take_along_axis(entrants, jnp.argmax(score, -1)[..., None], -1)[..., 0]


def _first_best(entrants: Array, score: Array) -> Array:
    """``[..., k]`` entrants and their scores -> ``[...]`` the first entrant of the best score."""
    return _platform_dependent(entrants, score, cpu=_first_best_reduce,
                               default=_first_best_select)


def _pick_by_select(second: Array, *arrays: Array) -> tuple[Array, ...]:
    """Row ``2 i + second[i]`` of each ``[2 p, ...]`` array, by a select (the GPU form)."""
    p = second.shape[0]
    return tuple(jnp.where(second.reshape((p,) + (1,) * (x.ndim - 1)),
                           x.reshape(p, 2, *x.shape[1:])[:, 1], x.reshape(p, 2, *x.shape[1:])[:, 0])
                 for x in arrays)


def _pick_by_gather(second: Array, *arrays: Array) -> tuple[Array, ...]:
    """As :func:`_pick_by_select`, by a gather (the CPU form: XLA:CPU then reads the offspring
    from memory instead of recomputing their mutation for both siblings)."""
    rows = 2 * jnp.arange(second.shape[0]) + second.astype(jnp.int32)
    return tuple(x[rows] for x in arrays)


def _pick_rows(second: Array, *arrays: Array) -> tuple[Array, ...]:
    """Row ``2 i + second[i]`` of each ``[2 p, ...]`` array (``second [p]`` bool)."""
    return _platform_dependent(second, *arrays, cpu=_pick_by_gather, default=_pick_by_select)


def _refill_ranks(ok: Array) -> tuple[Array, Array, Array, Array]:
    """``(i, c, count, r)`` of ``ok [N]``: the slot indices, the inclusive prefix count of
    ``ok`` slots, their number, and for each slot the rank ``(i - c) mod count`` of the ``ok``
    slot it would copy (the ``j``-th slot that is not ok has ``i - c = j``)."""
    i = jnp.arange(ok.shape[0], dtype=jnp.int32)
    c = jnp.cumsum(ok.astype(jnp.int32))
    count = c[-1]
    return i, c, count, (i - c) % jnp.maximum(count, 1)


def _refill_by_scatter(ok: Array) -> tuple[Array, Array]:
    """Sources of :func:`_refill_sources`: the ``ok`` slots scattered to their ranks, read at
    each slot's rank (the CPU form)."""
    i, c, count, r = _refill_ranks(ok)
    n = ok.shape[0]
    rows = jnp.zeros((n,), jnp.int32).at[jnp.where(ok, c - 1, n)].set(i, mode="drop")
    return rows[r], count


def _refill_by_search(ok: Array) -> tuple[Array, Array]:
    """As :func:`_refill_by_scatter`, by a binary search of the prefix count (``log2 N``
    unrolled gathers; the GPU form: no scatter, and ``N log N`` work where comparison-sums
    would do ``N^2``, which dominates a batch of searches)."""
    _, c, count, r = _refill_ranks(ok)
    rows = jnp.searchsorted(c, r, side="right", method="scan_unrolled").astype(jnp.int32)
    return jnp.minimum(rows, ok.shape[0] - 1), count


def _compaction(ok: Array) -> tuple[Array, Array]:
    """``[N]`` int32: for the ``j``-th slot that is not ``ok``, the ``(j mod count)``-th ``ok``
    slot (other entries unspecified); and ``count``, the number of ``ok`` slots."""
    return _platform_dependent(ok, cpu=_refill_by_scatter, default=_refill_by_search)


def _top_indices(score: Array, k: int) -> Array:
    """``[k]`` indices of the ``k`` largest scores, best first, ties to the smaller index."""
    return jnp.stack(_top_index_list(score, k))


def _better(v1, i1, v2, i2):
    """``(v1, i1)`` ranks before ``(v2, i2)``: a larger value, or the same and a smaller index."""
    return (v1 > v2) | ((v1 == v2) & (i1 < i2))


def _top_index_list(score: Array, k: int) -> tuple[Array, ...]:
    """As :func:`_top_indices`, as ``k`` scalars.

    No sort: one variadic reduction keeps a sorted top-``k`` list per element and merges lists
    (``k`` repeated argmax reductions would be ``k`` kernels).
    """
    if k > 8:
        return tuple(jax.lax.top_k(score, k)[1])
    n = score.shape[0]
    neg = jnp.full((n,), -jnp.inf, score.dtype)
    big = jnp.full((n,), np.iinfo(np.int32).max, jnp.int32)
    operands = [score, jnp.arange(n, dtype=jnp.int32)] + [neg, big] * (k - 1)
    init = [jnp.array(-jnp.inf, score.dtype), jnp.int32(np.iinfo(np.int32).max)] * k

    def merge(acc, x):
        top = [(acc[2 * t], acc[2 * t + 1]) for t in range(k)]
        for t in range(k):  # insert each entry of x into the sorted list
            v, i = x[2 * t], x[2 * t + 1]
            for slot in range(k):
                tv, ti = top[slot]
                b = _better(v, i, tv, ti)
                top[slot] = (jnp.where(b, v, tv), jnp.where(b, i, ti))
                v, i = jnp.where(b, tv, v), jnp.where(b, ti, i)
        return tuple(z for pair in top for z in pair)

    out = jax.lax.reduce(tuple(operands), tuple(init), merge, (0,))
    return out[1::2]


def _take_each(x: Array, indices: tuple[Array, ...]) -> Array:
    """``x[jnp.stack(indices)]``, one index at a time (a dynamic slice each): no index vector to
    store."""
    return jnp.stack([x[i] for i in indices])


def _first_best_and_sum(score: Array, values: Array) -> tuple[Array, Array, Array]:
    """The best ``score [N]``, its first index and the sum of ``values [N]``, in one variadic
    reduction (one pass instead of an argmax and a sum). The index is ``int32`` max where every
    score is NaN."""
    def merge(a, b):
        take = _better(b[0], b[1], a[0], a[1])
        return jnp.where(take, b[0], a[0]), jnp.where(take, b[1], a[1]), a[2] + b[2]

    return jax.lax.reduce(
        (score, jnp.arange(score.shape[0], dtype=jnp.int32), values),
        (jnp.float32(-jnp.inf), jnp.int32(np.iinfo(np.int32).max), jnp.float32(0.0)),
        merge, (0,))


def _rank_by_comparison(u: Array) -> Array:
    """``[p, g]`` rank of each entry of ``u [p, g]`` in its row (0 for the smallest; distinct
    values), by ``g`` comparisons instead of a sort."""
    g = u.shape[1]
    return sum((u[:, h:h + 1] < u).astype(jnp.int32) for h in range(g))


# == Random numbers ===============================================================================
# Every draw of a generation comes from one counter-based hash seeded by two threefry words:
# threefry for every draw of a generation would cost more than its grasp fitness on a CPU, and
# the operators need well-mixed, not cryptographic, numbers.
def _hash(x: Array) -> Array:
    """lowbias32 (C. Wellons, 2018): a fast, well-mixing bijection of uint32."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _seed(key: Array) -> Array:
    """uint32[2]: two threefry words of ``key`` that seed the counter-based hash."""
    return jax.random.bits(key, (2,), jnp.uint32)


def _hash_bits(seed: Array, shape: tuple) -> Array:
    """uint32 random bits of ``shape``: the counter ``0, 1, ...`` hashed under ``seed [2]``."""
    counter = jnp.arange(int(np.prod(shape)), dtype=jnp.uint32).reshape(shape)
    return _hash(_hash(counter * jnp.uint32(0x9E3779B9) + seed[0]) ^ seed[1])


def _bits(key: Array, shape: tuple) -> Array:
    """uint32 random bits of ``shape`` from ``key``."""
    return _hash_bits(_seed(key), shape)


def _to_uniform(bits: Array) -> Array:
    """float32 uniform on [0, 1), 24-bit resolution, from uint32 bits."""
    return (bits >> 8).astype(jnp.float32) * jnp.float32(2.0**-24)


def _below(bits: Array, p) -> Array:
    """``_to_uniform(bits) < p`` for a constant probability ``p`` (scalar or array), in integers."""
    threshold = np.ceil(np.clip(np.asarray(p, np.float64), 0.0, 1.0) * 2.0**24)
    return (bits >> 8) < jnp.asarray(threshold.astype(np.uint32))


def _index(bits: Array, size: int) -> Array:
    """int32 uniform in ``[0, size)`` from uint32 bits."""
    return jnp.minimum((_to_uniform(bits) * size).astype(jnp.int32), size - 1)


def _uniform(key: Array, shape: tuple) -> Array:
    """float32 uniform on [0, 1), 24-bit resolution."""
    return _to_uniform(_bits(key, shape))


def _irwin_hall(b0: Array, b1: Array) -> Array:
    """Approximately standard normal from two uint32 words: the sum of their four 16-bit halves.

    Mean 0, variance 1, support +-2*sqrt(3), resolution 2^-16; needs no transcendental function
    (slow on a CPU).
    """
    total = (b0 & 0xFFFF) + (b0 >> 16) + (b1 & 0xFFFF) + (b1 >> 16)
    return (total.astype(jnp.float32) * (1.0 / 65536.0) + (4.0 / 131072.0 - 2.0)) * np.sqrt(3.0)


def _normal(key: Array, shape: tuple) -> Array:
    """Approximately standard normal: the Irwin-Hall sum of four 16-bit uniforms."""
    b = _bits(key, (2, *shape))
    return _irwin_hall(b[0], b[1])

# == Operators ====================================================================================
# Pure functions of arrays; ``p`` pairs of parents, ``s`` children per pair (2 with
# keep_better_sibling, else 1), ``D`` genes, ``N`` population members.
class _Layout(NamedTuple):
    """Static description of the flat genome: which genes belong to which subtree."""

    size: int
    leaves: tuple  # ((groups, nodes), ...) in flat order; (0, size) for a leaf of rank != 2


def _layout(lower: PyTree) -> _Layout:
    leaves = []
    for leaf in jax.tree_util.tree_leaves(lower):
        leaf = np.asarray(leaf)
        leaves.append(tuple(leaf.shape) if leaf.ndim == 2 else (0, leaf.size))
    return _Layout(sum(g * n if g else n for g, n in leaves), tuple(leaves))


def _score(fitness: Array, feasible: Array, sign: float) -> Array:
    """``[N]`` ranking score, larger is better: ``sign * fitness``; infeasible and NaN are -inf."""
    ok = feasible & ~jnp.isnan(fitness)
    return jnp.where(ok, sign * fitness, -jnp.inf)


def _tournament(bits: Array, score: Array, size: int) -> Array:
    """``[p, 2]`` indices of two parents per pair: each the best of ``size`` members drawn with
    replacement (the first drawn wins ties). ``bits [p, 2 size]`` uint32, ``score [N]``."""
    n, p = score.shape[0], bits.shape[0]
    entrants = _index(bits, n)
    return _first_best(entrants.reshape(p, 2, size), score[entrants].reshape(p, 2, size))


def _subtree_draws(groups: int, crossover_groups: int) -> int:
    """Random words a leaf of ``groups`` groups needs for subtree crossover."""
    if groups == 0:  # an extra leaf: swapped whole or not
        return 1
    m = min(crossover_groups, groups)
    if m == groups:  # every group: one cut each
        return groups
    return 2 if m == 1 else 2 * groups  # which group and its cut, or a rank draw and a cut each


def _subtree_mask(bits: Array, leaves: tuple, crossover_groups: int) -> Array:
    """``[p, D]`` bool: the genes in the chosen subtrees (paper figure 3), from ``bits`` uint32
    (``_subtree_draws`` words per leaf of ``leaves``, see :class:`_Layout`)."""
    p = bits.shape[0]
    pieces, col = [], 0
    for groups, nodes in leaves:
        used = _subtree_draws(groups, crossover_groups)
        b = bits[:, col:col + used]
        col += used
        if groups == 0:  # an extra leaf is one node under the root: swapped whole
            pieces.append(jnp.broadcast_to(_below(b, 0.5), (p, nodes)))
            continue
        m = min(crossover_groups, groups)
        g = jnp.arange(groups)[:, None]
        if m == groups:
            chosen, cut = True, _index(b, nodes)[:, :, None]
        elif m == 1:
            chosen = g == _index(b[:, :1], groups)[:, :, None]  # [p, groups, 1]
            cut = _index(b[:, 1:], nodes)[:, :, None]
        else:  # the m groups with the smallest draws
            chosen = (_rank_by_comparison(b[:, :groups]) < m)[:, :, None]
            cut = _index(b[:, groups:], nodes)[:, :, None]
        leaf = chosen & (jnp.arange(nodes) >= cut)  # [p, groups, nodes]
        pieces.append(leaf.reshape(p, groups * nodes))
    return pieces[0] if len(pieces) == 1 else jnp.concatenate(pieces, axis=1)


def _crossover(a: Array, b: Array, mask: Array, bits: Array, rate: float,
               siblings: int) -> Array:
    """``[p, siblings, D]`` children of parents ``a, b [p, D]``: where ``mask [p, D]`` and the
    pair crosses over (``bits [p, 1]``, probability ``rate``), the first child takes ``b``'s gene
    and the second ``a``'s."""
    swap = _materialize_on_cpu(mask & _below(bits, rate))
    if siblings == 2:
        return jnp.stack([jnp.where(swap, b, a), jnp.where(swap, a, b)], axis=1)
    return jnp.where(swap, b, a)[:, None]


def _mutate(children: Array, mutate_bits: Array, new_bits: Array, rate: np.ndarray,
            lo: Array, hi: Array, scale: Array, kind: str) -> Array:
    """``children [p, s, D]`` with each gene mutated with probability ``rate [D]``
    (``mutate_bits [p, s D]``): a fresh uniform draw in ``[lo, hi]`` (``kind="uniform"``,
    ``new_bits [p, s D]``) or a step of ``scale * (hi - lo)`` times an approximately normal draw
    (``"gaussian"``, ``new_bits [p, 2 s D]``); bounds are not applied."""
    p, s, d = children.shape
    mutate = _below(mutate_bits.reshape(p, s, d), rate)
    width = hi - lo
    if kind == "uniform":
        new = lo + _to_uniform(new_bits.reshape(p, s, d)) * width
    else:
        z = _irwin_hall(new_bits[:, :s * d], new_bits[:, s * d:]).reshape(p, s, d)
        new = children + (scale * width) * z
    return jnp.where(mutate, new, children)


def _reflect(x: Array, lo: Array, hi: Array) -> Array:
    """Fold ``x`` back into ``[lo, hi]`` by mirror reflection (period ``2 (hi - lo)``); the final
    clip only catches rounding at the ends."""
    width = hi - lo
    safe = jnp.where(width > 0, width, 1.0)
    period = 2.0 * safe
    y = _floor_mod(x - lo, period)
    y = jnp.where(y > safe, period - y, y)
    return jnp.where(width > 0, jnp.clip(lo + y, lo, hi), lo)


def _into_bounds(x: Array, lo: Array, hi: Array, mode: str) -> Array:
    """``x`` brought into ``[lo, hi]``: ``"clip"`` or ``"reflect"`` (:func:`_reflect`)."""
    return jnp.clip(x, lo, hi) if mode == "clip" else _reflect(x, lo, hi)


def _better_siblings(score: Array, *arrays: Array) -> tuple[Array, ...]:
    """The better child of each pair: row ``2 i`` or ``2 i + 1`` of each ``[2 p, ...]`` array, by
    ``score [2 p]`` (the first on ties)."""
    score = score.reshape(-1, 2)
    return _pick_rows(score[:, 1] > score[:, 0], *arrays)


def _with_elites(score: Array, members: tuple, k: int, children: tuple) -> tuple:
    """The ``k`` best of ``members`` (arrays ``[N, ...]`` ranked by ``score [N]``, ties to the
    smaller index), best first, before each array of ``children``."""
    elite = _top_index_list(score, k)
    return tuple(jnp.concatenate([_take_each(x, elite), y]) for x, y in zip(members, children))


def _refill_sources(ok: Array) -> tuple[Array, Array]:
    """Where each of ``N`` slots copies its genome from, and the number of ``ok`` slots.

    ``ok`` slots keep their own genome; the ``j``-th slot that is not ok gets the ``(j mod
    count)``-th ok one (a compaction by prefix count). If none is ok every slot keeps its own.
    """
    src, count = _compaction(ok)
    return jnp.where(ok | (count == 0), jnp.arange(ok.shape[0], dtype=jnp.int32), src), count


def _refill(population: Array, fitness: Array, feasible: Array) -> tuple[Array, Array, Array]:
    """Infeasible (or NaN) slots refilled with copies of the feasible members, in turn (no sort):
    every slot gets a feasible genome, or (none feasible) every slot keeps its own."""
    ok = feasible & ~jnp.isnan(fitness)
    src, count = _refill_sources(ok)
    return population[src], fitness[src], jnp.broadcast_to(count > 0, ok.shape)


def _generations(num_generations) -> int:
    if not isinstance(num_generations, (int, np.integer)) or num_generations < 0:
        raise ValueError(f"num_generations must be an integer >= 0, got {num_generations!r}")
    return int(num_generations)

# == The engine ==================================================================================
class GeneticSearch:
    """Tree-genome genetic search; every method is pure, jit-able and vmap-able.

    Args:
      fitness: ``fitness(genome, *args) -> value`` or ``-> (value, feasible)``, for ONE genome (a
        pytree like ``lower``); the engine vmaps it over the population. ``args`` are problem data
        passed to ``init``/``step``/``run`` (vmap over them to solve many problems). May be ``None``
        for callers that only use ``ask``/``tell``.
      lower, upper: per-gene bounds, pytrees of float arrays of the same structure, ``lower <=
        upper``, finite.
      population_size, maximize, **config: see :class:`SearchConfig`.
      fitness_args: problem data bound to the search (a tuple, e.g. ``(box,)``): ``init``,
        ``step``, ``run`` and ``compile_run`` called without ``args`` pass these. They travel
        as arguments of the compiled programs, not as constants folded into them, so a search
        with bound data and one given the same data per call run the same program.
      init_transform: ``init_transform(u) -> genomes``: maps ``u [n, D]``, uniform draws on
        ``[0, 1)`` (one per gene, in the flat order of ``ravel_pytree(lower)``), to ``[n, D]``
        flat initial genomes within the bounds; default ``lower + u (upper - lower)``. Lets a
        problem seed its initial population where good genomes are likely (jit-able; the
        draws stay the engine's, so runs stay reproducible).
    """

    def __init__(self, fitness: Callable | None, lower: PyTree, upper: PyTree,
                 population_size: int = 400, maximize: bool = True,
                 fitness_args: tuple = (), init_transform: Callable | None = None, **config):
        self.config = SearchConfig(population_size=population_size, maximize=maximize, **config)
        self.config.validate()
        if jax.tree_util.tree_structure(lower) != jax.tree_util.tree_structure(upper):
            raise ValueError("lower and upper must have the same pytree structure")
        lo_flat, self._unravel = ravel_pytree(jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, jnp.float32), lower))
        hi_flat, _ = ravel_pytree(jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, jnp.float32), upper))
        lo_np, hi_np = np.asarray(lo_flat), np.asarray(hi_flat)
        if lo_np.size == 0:
            raise ValueError("the genome has no genes")
        if not (np.all(np.isfinite(lo_np)) and np.all(np.isfinite(hi_np))):
            raise ValueError("bounds must be finite")
        if np.any(lo_np > hi_np):
            raise ValueError("every lower bound must be <= its upper bound")
        self.fitness = fitness
        self.fitness_args = tuple(fitness_args)
        self.init_transform = init_transform
        self.lower, self.upper = lower, upper
        self._lo, self._hi = lo_flat, hi_flat
        self._layout = _layout(lower)
        c = self.config
        d = self._layout.size
        self._rate = self._per_gene(c.mutation_rate, 1.0 / d, "mutation_rate")
        self._scale = None if callable(c.mutation_scale) else self._per_gene(
            c.mutation_scale, 0.1, "mutation_scale")
        self._sign = 1.0 if c.maximize else -1.0
        self.num_children = c.population_size - c.num_elites
        self.num_offspring = 2 * self.num_children if c.keep_better_sibling else self.num_children
        self._rate_np = np.asarray(self._rate)
        self._columns = self._draw_columns()
        self._init_jit = jax.jit(self._init)
        self.ask = jax.jit(self._ask)
        self.tell = jax.jit(self._tell)
        self._step_jit = jax.jit(self._step)
        self._run = jax.jit(self._run_impl, static_argnums=(1,))

    def _args(self, args: tuple) -> tuple:
        """The call's problem data, or the bound ``fitness_args`` where it passes none."""
        return tuple(args) if args else self.fitness_args

    def init(self, key: Array, *args) -> EvolutionState:
        """The initial population (jitted): uniform draws, infeasible ones redrawn up to
        ``init_rounds`` times; ``args`` (default ``fitness_args``) go to the fitness."""
        return self._init_jit(key, *self._args(args))

    def lower_init(self, key: Array, *args) -> jax.stages.Lowered:
        """:meth:`init`'s program lowered for these shapes (``.compile()`` gives a program
        called as ``f(key, *args)`` with every argument given; ``.out_info`` the state's
        shapes), so that it can be compiled ahead of time, in another thread."""
        return self._init_jit.lower(key, *self._args(args))

    def step(self, key: Array, state: EvolutionState, *args) -> EvolutionState:
        """One generation (jitted), as :meth:`run`'s loop computes it."""
        return self._step_jit(key, state, *self._args(args))

    # -- helpers -----------------------------------------------------------------------------
    def _per_gene(self, value, default, name) -> Array:
        if value is None:
            value = default
        if isinstance(value, (int, float)):
            return jnp.full((self._layout.size,), float(value), jnp.float32)
        flat, _ = ravel_pytree(jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32),
                                                      value))
        if flat.shape != (self._layout.size,):
            raise ValueError(f"{name} must be a scalar or a pytree like the bounds")
        return flat

    def _draw_columns(self) -> dict:
        """Column ranges of the per-pair random words of one generation, ``name -> (start, stop)``.

        All draws of a generation are one hash over one ``[num_children, width]`` array.
        """
        c, lay = self.config, self._layout
        d, s = lay.size, (2 if c.keep_better_sibling else 1)
        widths = {"entrants": 2 * c.tournament_size, "cross": 1}
        if c.crossover == "uniform":
            widths["swap"] = d
        else:
            widths["subtree"] = sum(_subtree_draws(g, c.crossover_groups) for g, _ in lay.leaves)
        widths["mutate"] = s * d
        widths["new"] = (2 if c.mutation == "gaussian" else 1) * s * d
        start, out = 0, {}
        for name, w in widths.items():
            out[name] = (start, start + w)
            start += w
        return out

    def _evaluate(self, flat_population: Array, args) -> tuple[Array, Array]:
        def one(genome):
            out = self.fitness(genome, *args)
            if isinstance(out, tuple):
                value, feasible = out
            else:
                value, feasible = out, True
            return jnp.asarray(value, jnp.float32), jnp.asarray(feasible, bool)

        return _stored_once(_vmap_population_last(one, jax.vmap(self._unravel)(flat_population)))

    def _score(self, fitness: Array, feasible: Array) -> Array:
        """Larger is better; infeasible and NaN are -inf."""
        return _score(fitness, feasible, self._sign)

    def _sample_uniform(self, seed: Array, n: int) -> Array:
        """``[n, D]`` genomes uniform in the bounds (or ``init_transform`` of the uniform
        draws), from ``seed [2]`` (see :func:`_seed`)."""
        u = _to_uniform(_hash_bits(seed, (n, self._layout.size)))
        if self.init_transform is not None:
            return jnp.clip(self.init_transform(u).astype(self._lo.dtype), self._lo, self._hi)
        return self._lo + u * (self._hi - self._lo)

    def _with_best(self, state: EvolutionState, population, fitness, feasible):
        """The new population in ``state``, best so far updated; and the sum of its fitness."""
        score = self._score(fitness, feasible)
        best, i, total = _first_best_and_sum(score, fitness)
        i = jnp.minimum(i, score.shape[0] - 1)
        old = jnp.where(state.best_feasible, self._sign * state.best_fitness, -jnp.inf)
        better = best > old
        state = state._replace(
            population=population, fitness=fitness, feasible=feasible,
            best_genome=jnp.where(better, population[i], state.best_genome),
            best_fitness=jnp.where(better, self._sign * best, state.best_fitness),
            best_feasible=state.best_feasible | better)
        return state, total

    # -- the ask/tell interface --------------------------------------------------------------
    def _init(self, key: Array, *args) -> EvolutionState:
        n = self.config.population_size
        if self.fitness is not None:  # the initialisation rounds of the search loop
            seeds, rounds = self._init_schedule(key)
            scale = self._mutation_scale(jnp.int32(0))  # unused: no breeding in these rounds
            body = lambda state, xs: (self._iterate(xs[0], scale, xs[1], state, args)[0], None)
            return jax.lax.scan(body, self._empty_state(), (seeds, _opaque(rounds)))[0]
        # ask/tell only: nothing is evaluated yet
        state = self._empty_state()._replace(
            population=self._sample_uniform(_seed(jax.random.split(key)[0]), n),
            fitness=jnp.full((n,), -self._sign * jnp.inf, jnp.float32))
        state = state._replace(best_genome=state.population[0])
        return self._with_best(state, *_refill(
            state.population, state.fitness, state.feasible))[0]

    def _empty_state(self) -> EvolutionState:
        """The state before initialisation: every slot empty (zeros, infeasible)."""
        n, d = self.config.population_size, self._layout.size
        return EvolutionState(
            population=jnp.zeros((n, d), self._lo.dtype), fitness=jnp.zeros((n,), jnp.float32),
            feasible=jnp.zeros((n,), bool), best_genome=jnp.zeros((d,), self._lo.dtype),
            best_fitness=jnp.float32(-self._sign * jnp.inf), best_feasible=jnp.bool_(False),
            generation=jnp.int32(0), evaluations=jnp.int32(0))

    def _init_schedule(self, key: Array) -> tuple[Array, Array]:
        """Seeds ``[R + 1, 2]`` and numbers ``[R + 1]`` of the initialisation rounds: round 0
        draws with ``split(key)[0]``, round ``r >= 1`` with ``fold_in(split(key)[1], r - 1)``."""
        k0, k1 = jax.random.split(key)
        keys = [k0] + [jax.random.fold_in(k1, i) for i in range(self.config.init_rounds)]
        return (jnp.stack([_seed(k) for k in keys]),
                jnp.arange(1 + self.config.init_rounds, dtype=jnp.int32))

    def _ask(self, key: Array, state: EvolutionState) -> tuple[PyTree, EvolutionState]:
        """Offspring to evaluate: a batched genome pytree with ``num_offspring`` members."""
        return jax.vmap(self._unravel)(self._breed(key, state)), state

    def _mutation_scale(self, generation: Array) -> Array:
        c = self.config
        return c.mutation_scale(generation) if callable(c.mutation_scale) else self._scale

    def _breed(self, key: Array, state: EvolutionState) -> Array:
        """``[num_offspring, D]`` children of ``state`` (flat genomes)."""
        return self._offspring(_seed(key), state, self._mutation_scale(state.generation))

    def _offspring(self, seed: Array, state: EvolutionState, scale: Array) -> Array:
        """``[num_offspring, D]`` children; ``seed [2]`` uint32, ``scale`` the mutation scale."""
        c = self.config
        p, d = self.num_children, self._layout.size
        cols = self._columns
        bits = _materialize_on_cpu(_hash_bits(seed, (p, max(stop for _, stop in cols.values()))))
        part = lambda name: bits[:, cols[name][0]:cols[name][1]]

        winners = _tournament(part("entrants"), self._score(state.fitness, state.feasible),
                              c.tournament_size)
        a, b = state.population[winners[:, 0]], state.population[winners[:, 1]]  # [p, D]
        if c.crossover == "uniform":
            mask = _below(part("swap"), 0.5)
        else:
            mask = _subtree_mask(part("subtree"), self._layout.leaves, c.crossover_groups)
        children = _crossover(a, b, mask, part("cross"), c.crossover_rate,
                              2 if c.keep_better_sibling else 1)
        children = _mutate(children, part("mutate"), part("new"), self._rate_np, self._lo,
                           self._hi, scale, c.mutation)
        children = _into_bounds(children, self._lo, self._hi, c.bounds)
        return children.reshape(-1, d)

    def _tell(self, state: EvolutionState, population: PyTree, fitness: Array,
              feasible: Array | None = None) -> EvolutionState:
        flat = jax.vmap(lambda g: ravel_pytree(g)[0])(population)
        fitness = jnp.asarray(fitness, jnp.float32)
        feasible = jnp.ones(fitness.shape, bool) if feasible is None else jnp.asarray(
            feasible, bool)
        return self._tell_flat(state, flat, fitness, feasible)[0]

    def _tell_flat(self, state, flat, fitness, feasible) -> tuple[EvolutionState, Array]:
        """The next state, and the sum of its fitness values (for the history)."""
        state = state._replace(generation=state.generation + 1,
                               evaluations=state.evaluations + self.num_offspring)
        members = self._members(state, flat, fitness, feasible)
        return self._with_best(state, *_refill(*members))

    def _members(self, state, flat, fitness, feasible) -> tuple[Array, Array, Array]:
        """The next population before survival: the elites of ``state`` and the surviving
        children of the ``num_offspring`` evaluated ``flat`` (``[N, D]``, ``[N]``, ``[N]``)."""
        c = self.config
        if c.keep_better_sibling:
            flat, fitness, feasible = _better_siblings(self._score(fitness, feasible), flat,
                                                       fitness, feasible)
        if c.num_elites:
            flat, fitness, feasible = _with_elites(
                self._score(state.fitness, state.feasible),
                (state.population, state.fitness, state.feasible), c.num_elites,
                (flat, fitness, feasible))
        return flat, fitness, feasible

    def _iterate(self, seed: Array, scale: Array, init_round: Array, state: EvolutionState,
                 args) -> tuple[EvolutionState, Array]:
        """One pass of the search loop: one generation, or initialisation round ``init_round``.

        ``init_round`` (int32 scalar): ``r >= 0`` for initialisation round ``r``, negative for
        a generation. The initialisation runs in the loop so that a whole run compiles the
        fitness once: round 0 fills every slot with a uniform draw, round ``r >= 1`` redraws
        the slots still infeasible, and after round ``init_rounds`` infeasible slots are
        refilled and the best so far is set. A round evaluates
        ``max(N, num_offspring)`` draws, as a generation evaluates its offspring (and, where
        ``N > num_offspring``, ``N - num_offspring`` repeats of them); the first ``N`` draws
        fill the slots. Both kinds of pass are computed and one is selected (:func:`_switch`).
        Returns the next state and the sum of its fitness values (for the history).
        """
        c = self.config
        n, m = c.population_size, self.num_offspring
        rows = max(n, m)
        init = init_round >= 0

        draw = lambda: self._sample_uniform(seed, rows)

        def breed():  # with N > num_offspring, repeats of the offspring fill the other rows
            children = self._offspring(seed, state, scale)
            return children if rows == m else children[jnp.arange(rows) % m]

        candidates = _materialize_on_cpu(_switch(init, draw, breed))
        fitness, feasible = self._evaluate(candidates, args)

        def redrawn():  # round 0 fills every slot, later rounds the infeasible ones
            bad = (init_round == 0) | ~(state.feasible & ~jnp.isnan(state.fitness))
            pick = lambda new, old: jnp.where(
                bad.reshape((n,) + (1,) * (old.ndim - 1)), new[:n], old)
            return (pick(candidates, state.population), pick(fitness, state.fitness),
                    pick(feasible, state.feasible))

        flat, fit, feas = _switch(init, redrawn, lambda: self._members(
            state, candidates[:m], fitness[:m], feasible[:m]))
        state = state._replace(
            generation=state.generation + jnp.where(init, 0, 1).astype(jnp.int32),
            evaluations=state.evaluations + jnp.where(init, rows, m).astype(jnp.int32),
            # until a feasible genome is seen the "best" is the first slot
            best_genome=jnp.where(init & ~state.best_feasible, flat[0], state.best_genome))
        unsettled = init & (init_round < c.init_rounds)  # a round before the last: no survival
        return _switch(
            unsettled,
            lambda: (state._replace(population=flat, fitness=fit, feasible=feas),
                     jnp.float32(0.0)),
            lambda: self._with_best(state, *_refill(flat, fit, feas)))

    def _step(self, key: Array, state: EvolutionState, *args) -> EvolutionState:
        # a generation as run's loop body computes it (see _run_impl)
        return self._iterate(_seed(key), self._mutation_scale(state.generation),
                             _opaque(jnp.int32(-1)), state, args)[0]

    # -- whole runs ----------------------------------------------------------------------------
    def _run_impl(self, key: Array, num_generations: int, state: EvolutionState | None, args):
        k_init, k_gen = jax.random.split(key)
        # Everything a generation needs from its number is computed before the loop, so that the
        # loop body has no threefry and no schedule: generation g uses step(fold_in(k_gen, g)).
        first = jnp.int32(0) if state is None else state.generation
        generations = first + jnp.arange(num_generations, dtype=jnp.int32)
        seeds = jax.vmap(lambda g: _seed(jax.random.fold_in(k_gen, g)))(generations)
        rounds, skip = jnp.full((num_generations,), -1, jnp.int32), 0
        if state is None:  # the initialisation rounds run first, in the same loop
            init_seeds, init_rounds = self._init_schedule(k_init)
            skip = init_rounds.shape[0]
            seeds = jnp.concatenate([init_seeds, seeds])
            generations = jnp.concatenate([jnp.zeros((skip,), jnp.int32), generations])
            rounds = jnp.concatenate([init_rounds, rounds])
            state = self._empty_state()
        # Every iteration, of a resumed run or of an unrolled loop's remainder too, is the same
        # loop body: the same compiled arithmetic, so a split run gives the same genomes bit
        # for bit (the rounds are opaque: XLA cannot specialise the body on them).
        rounds = _opaque(rounds)
        scales = (jax.vmap(self.config.mutation_scale)(generations)
                  if callable(self.config.mutation_scale) else None)

        def body(state, xs):
            seed, scale, init_round = xs
            state, total = self._iterate(seed, self._scale if scale is None else scale,
                                         init_round, state, args)
            # After survival either every member is feasible or none is (see _refill).
            ok = state.feasible[0]
            stats = jnp.stack([state.best_fitness,
                               jnp.where(ok, total / state.fitness.shape[0], jnp.nan),
                               ok.astype(jnp.float32)])
            return state, stats

        state, stats = jax.lax.scan(body, state, (seeds, scales, rounds),
                                    length=skip + num_generations, unroll=self.config.unroll)
        stats = stats[skip:]
        history = History(best=stats[:, 0], mean=stats[:, 1], feasible_fraction=stats[:, 2])
        return RunResult(self._unravel(state.best_genome), state.best_fitness,
                         state.best_feasible, state, history)

    def run(self, key: Array, num_generations: int, *args,
            state: EvolutionState | None = None) -> RunResult:
        """Run ``num_generations`` generations with ``lax.scan``.

        Starts from ``init(split(key)[0])``, or continues ``state`` (a resumed run gives the same
        result as an uninterrupted one with the same key).
        """
        return self._run(key, _generations(num_generations), state, self._args(args))

    def compile_run(self, key: Array, num_generations: int, *args,
                    state: EvolutionState | None = None) -> Callable:
        """:meth:`run`'s program compiled ahead of time, as ``f(key, state, *args) ->
        RunResult`` (``state`` ``None`` where it was compiled without one).

        The arguments fix only shapes and dtypes (``jax.ShapeDtypeStruct`` leaves will do,
        ``state``'s too), so the program can be compiled in another thread, while this one
        computes (XLA compiles with Python's GIL released); its results are :meth:`run`'s.
        """
        compiled = self._run.lower(key, _generations(num_generations), state,
                                   self._args(args)).compile()
        return lambda key, state, *args: compiled(key, state, self._args(args))

    def best_index(self, best_fitness: Array, best_feasible: Array) -> Array:
        """Index (along the last axis) of the best of a batch of searches.

        ``best_fitness``/``best_feasible`` are ``[..., B]`` (e.g. ``run_batch(...).best_fitness``).
        The engine's ranking: a search that found a feasible genome beats one that did not, then
        the better fitness in the search's sense (``maximize``); NaN counts as infeasible; ties
        go to the smaller index (index 0 when no search found a feasible genome).
        """
        return jnp.argmax(self._score(jnp.asarray(best_fitness, jnp.float32),
                                      jnp.asarray(best_feasible, bool)), axis=-1)

    def rank(self, best_fitness: Array, best_feasible: Array) -> Array:
        """Indices of a batch of searches, best first, in :meth:`best_index`'s ranking
        (``[..., B]`` in, ``[..., B]`` int out; stable, so ties keep the smaller index first:
        ``rank(...)[..., 0] == best_index(...)``)."""
        score = self._score(jnp.asarray(best_fitness, jnp.float32),
                            jnp.asarray(best_feasible, bool))
        return jnp.argsort(-score, axis=-1, stable=True)

    def _batched(self, num_generations: int, axes: tuple, groups: int = 1,
                 chunk: int | None = None) -> Callable:
        """The jitted batched run for :func:`run_batch`, compiled once per setting.

        Called as ``fn(keys, state, *args)``, ``state`` ``None`` (each search starts from
        ``init``) or a batched :class:`EvolutionState` to continue.  ``chunk=None`` vmaps all
        ``B`` searches together.  Otherwise the batch is viewed as
        ``[groups, B / (groups * chunk), chunk]``: ``groups`` (one per device) are vmapped
        (and sharded), inside each the chunks of ``chunk`` vmapped searches run one after
        another (``lax.map``).
        """
        cache = self.__dict__.setdefault("_batched_cache", {})
        key = (num_generations, axes, groups, chunk)
        if key not in cache:
            # ``None`` is an empty pytree: vmap and lax.map pass it through unchanged.
            one = jax.vmap(lambda k, s, *a: self._run_impl(k, num_generations, s, a),
                           in_axes=(0, 0, *axes))
            if chunk is None:
                cache[key] = jax.jit(one)
            else:
                def chunked(keys, state, *args):
                    b = keys.shape[0]
                    view = lambda x: x.reshape(groups, b // (groups * chunk), chunk, *x.shape[1:])
                    batched = [i for i, ax in enumerate(axes) if ax == 0]
                    data = (keys, state, *[args[i] for i in batched])

                    def per_group(data):
                        def per_chunk(data):
                            full = list(args)
                            for i, x in zip(batched, data[2:]):
                                full[i] = x
                            return one(data[0], data[1], *full)
                        return jax.lax.map(per_chunk, data)

                    out = jax.vmap(per_group)(jax.tree_util.tree_map(view, data))
                    return jax.tree_util.tree_map(lambda x: x.reshape(b, *x.shape[3:]), out)
                cache[key] = jax.jit(chunked)
        return cache[key]

    def genome(self, flat: Array) -> PyTree:
        """The genome pytree of a flat gene vector ``[D]`` (as stored in the state)."""
        return self._unravel(flat)


# == Batches of searches ==========================================================================
# run_batch's default chunk sizes: a chunk's population stays in cache (a CPU), or its
# generation's intermediates do (a GPU); benchmarks/throughput.py's batch case measures them.
CPU_CHUNK_SIZE = 8  # searches vmapped together on a CPU device
ACCELERATOR_CHUNK_MEMBERS = 51_200  # population members vmapped together on a GPU/TPU device


def auto_chunk_size(search: GeneticSearch, searches_per_device: int,
                    backend: str | None = None) -> int:
    """``run_batch``'s ``chunk_size="auto"``: at most :data:`CPU_CHUNK_SIZE` searches on a CPU,
    at most ``ACCELERATOR_CHUNK_MEMBERS // population_size`` on a GPU or TPU (at least 1),
    balanced so that the chunks of a device are equal or nearly (little padding)."""
    backend = backend or jax.default_backend()
    target = (CPU_CHUNK_SIZE if backend == "cpu"
              else max(1, ACCELERATOR_CHUNK_MEMBERS // search.config.population_size))
    n = max(1, int(searches_per_device))
    chunks = -(-n // target)
    return -(-n // chunks)


def run_batch(search: GeneticSearch, keys: Array, *args, num_generations: int,
              in_axes: int | None | tuple = 0, shard: bool = True,
              chunk_size: int | None | str = "auto",
              state: EvolutionState | None = None) -> RunResult:
    """Run ``B`` independent searches in one call, sharded over all local devices.

    Search ``i`` gives what ``search.run(keys[i], num_generations, *args_i, state=state_i)``
    gives (up to float32 rounding of the vmapped fitness, see ``chunk_size``).

    Args:
      keys: ``[B]`` PRNG keys (``jax.random.split(key, B)``), one per search.
      args: problem data for the fitness; each batched along axis 0 (``in_axes=0``, e.g. B boxes)
        or shared by every search (``None``); a tuple gives one entry per argument. With no
        ``args`` the search's bound ``fitness_args`` are passed, shared by every search.
      state: ``None`` (each search starts from ``init``), or a batched :class:`EvolutionState`
        (every leaf ``[B, ...]``, e.g. the ``.state`` of an earlier ``run_batch`` with the same
        keys) to continue: a batch run in chunks of generations, or resumed from
        :func:`save_state`/:func:`load_state`, gives the same result as one uninterrupted call.
      shard: spread the batch over ``jax.local_devices()`` along a 1-D mesh axis ``"batch"``. B is
        padded to a multiple of the device count and trimmed afterwards; the results do not
        depend on the number of devices.
      chunk_size: how many searches each device evolves together (vmapped); the chunks of a
        device run one after another.  ``None``: all of them at once.  ``"auto"`` (default,
        :func:`auto_chunk_size`): up to :data:`CPU_CHUNK_SIZE` (8) searches on CPUs, where
        the population of a few searches stays in cache; up to
        :data:`ACCELERATOR_CHUNK_MEMBERS` (51 200) population members (128 searches of 400) on
        GPUs and TPUs, whose generation's intermediates then stay in cache; balanced so that
        little padding is needed.  Results do not depend on it (up to float32 rounding of the
        vmapped fitness, which XLA may sum in another order).

    Returns a :class:`RunResult` whose every leaf has a leading ``[B]`` axis.
    """
    if not args and search.fitness_args:  # the bound data: one problem for every search
        args, in_axes = search.fitness_args, None
    axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
    if len(axes) != len(args):
        raise ValueError("in_axes must have one entry per argument")
    b = int(keys.shape[0])
    devices = jax.local_devices() if shard else [None]
    groups = len(devices)
    if chunk_size == "auto":
        chunk_size = auto_chunk_size(search, -(-b // groups))
    if chunk_size is not None:
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) \
                or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive integer, None or 'auto', "
                             f"got {chunk_size!r}")
        chunk_size = min(int(chunk_size), -(-b // groups))
        if chunk_size * groups >= b:
            chunk_size = None  # one chunk per device: a plain vmap
    multiple = groups * (chunk_size or 1)
    pad = (-b) % multiple

    def padded(x):
        return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x

    if state is not None:
        lead = {int(np.shape(x)[0]) if np.ndim(x) else None
                for x in jax.tree_util.tree_leaves(state)}
        if lead != {b}:
            raise ValueError(f"state must be a batched EvolutionState with a leading axis of "
                             f"{b} (one entry per key)")
        state = jax.tree_util.tree_map(padded, state)
    keys = padded(keys)
    args = tuple(jax.tree_util.tree_map(padded, arg) if ax == 0 else arg
                 for arg, ax in zip(args, axes))
    fn = search._batched(int(num_generations), axes, groups, chunk_size)
    if shard:
        mesh = Mesh(np.asarray(devices), ("batch",))
        batched = NamedSharding(mesh, PartitionSpec("batch"))
        shared = NamedSharding(mesh, PartitionSpec())
        keys = jax.device_put(keys, batched)
        state = jax.tree_util.tree_map(lambda x: jax.device_put(x, batched), state)
        args = tuple(
            jax.tree_util.tree_map(lambda x: jax.device_put(x, batched), arg) if ax == 0
            else jax.tree_util.tree_map(lambda x: jax.device_put(x, shared), arg)
            for arg, ax in zip(args, axes))
    out = fn(keys, state, *args)
    return jax.tree_util.tree_map(lambda x: x[:b], out)


# == Checkpoints ==================================================================================
def save_state(path: str | os.PathLike, state: EvolutionState) -> None:
    """Write ``state`` to ``path`` (``.npz``) atomically: a crash never leaves a partial file."""
    from jaxgrasp.atomic import write_npz

    write_npz(path, **state._asdict())


def load_state(path: str | os.PathLike) -> EvolutionState:
    """Read a state written by :func:`save_state`."""
    with np.load(os.fspath(path)) as data:
        missing = set(EvolutionState._fields) - set(data.files)
        if missing:
            raise ValueError(f"{path}: not a jaxgrasp checkpoint (missing {sorted(missing)})")
        return EvolutionState(**{name: jnp.asarray(data[name])
                                 for name in EvolutionState._fields})
