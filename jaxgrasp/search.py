"""The grasp search of a :class:`~jaxgrasp.problem.GraspProblem`: the engine bound to the
problem's object and mutation schedule, runs in chunks, and the best of K restarts.

Example::

    search = problem.search(population_size=400, generations=5000)
    result = search.run(jax.random.key(0), 5000)              # one search
    batch = run_restarts(search, jax.random.key(0), 8)        # 8 searches, leaves [8, ...]
    best = restart_state(batch.state, best_restart(search, batch.state))
"""

from __future__ import annotations

import collections
import functools
import math
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Executor

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import evolve
from jaxgrasp.evolve import EvolutionState, GeneticSearch, History, RunResult

__all__ = [
    "ARCHIVE_EVERY",
    "ARCHIVE_PER_CANDIDATE",
    "GraspSearch",
    "archive_due",
    "archive_state",
    "best_restart",
    "candidate_grasps",
    "hold_jobs",
    "init_restarts",
    "physics_pick",
    "pick_held",
    "restart_keys",
    "restart_ranking",
    "restart_state",
    "run_archived",
    "run_chunks",
    "run_chunks_archived",
    "run_restarts",
    "set_verdicts",
    "state_members",
]


class GraspSearch(GeneticSearch):
    """A :class:`~jaxgrasp.evolve.GeneticSearch` whose mutation schedule spans ``generations``.

    Made by :meth:`GraspProblem.search <jaxgrasp.problem.GraspProblem.search>`. The object is
    bound (``fitness_args``), so ``run(key)`` needs no argument. The mutation scale anneals
    over exactly ``generations`` generations, so a run must end there: :meth:`run` from
    scratch runs all of them (``num_generations`` may be left out), a run continuing
    ``state`` (chunks, as the CLI runs) may not pass the end; anything else raises.
    """

    def __init__(self, problem, generations: int, fitness: Callable, fitness_args: tuple,
                 init_transform: Callable | None = None, **config):
        self.problem = problem
        self.generations = int(generations)
        self._programs: dict = {}  # (what, shapes) -> thunk of a compiled program, kept
        self._programs_lock = threading.Lock()
        super().__init__(fitness, problem.lower, problem.upper, fitness_args=fitness_args,
                         init_transform=init_transform, **config)

    def _kept(self, spec, make: Callable) -> Callable:
        """A thunk of ``make()`` run once per hashable ``spec`` on this search and kept: the
        chunked runs (:func:`run_chunks`) of other keys, e.g. other seeds, with the same
        shapes share their compiled programs instead of tracing and compiling them again."""
        with self._programs_lock:
            if spec not in self._programs:
                self._programs[spec] = functools.cache(make)
            return self._programs[spec]

    def check_generations(self, num_generations: int | None = None,
                          state: EvolutionState | None = None) -> int:
        """``num_generations`` (``None``: what is left of the schedule after ``state``),
        checked against the schedule; raises ``ValueError`` on a mismatch."""
        generation = None if state is None else getattr(state, "generation", None)
        if state is None:
            start = 0
        elif (isinstance(generation, (jax.Array, np.ndarray, int))
              and not isinstance(generation, jax.core.Tracer)):
            start = int(np.max(np.asarray(generation)))
        else:  # shapes only (a program compiled ahead of time) or traced
            start = None
        if num_generations is None:
            if start is None:
                raise ValueError("num_generations is needed to continue an abstract state")
            return self.generations - start
        n = evolve._generations(num_generations)
        end = n if start is None else start + n
        if state is None and end != self.generations:
            why = f"a run from scratch must run all of them, not {n}"
        elif state is not None and end > self.generations:
            why = (f"a run continuing generation {start} may run at most "
                   f"{self.generations - start}, not {n}" if start is not None else
                   f"a run may not pass its end ({n} generations)")
        else:
            return n
        raise ValueError(f"this search's mutation schedule spans {self.generations} generations "
                         f"(problem.search(generations={self.generations})): {why}; make the "
                         f"search with generations={n} for a run of {n}")

    def run(self, key: jax.Array, num_generations: int | None = None, *args,
            state: EvolutionState | None = None) -> RunResult:
        """:meth:`GeneticSearch.run`, ``num_generations`` checked against the schedule
        (default: the rest of it)."""
        return super().run(key, self.check_generations(num_generations, state), *args,
                           state=state)

    def _contact_layout_row(self, flat: jax.Array) -> jax.Array:
        return self.problem.contact_layout(self.genome(flat)).reshape(-1)

    @functools.cached_property
    def _layouts(self) -> Callable:
        return jax.jit(jax.vmap(self._contact_layout_row))

    @functools.cached_property
    def _members_program(self) -> Callable:
        def members(state):
            genomes, fitness, feasible = _member_rows(state)
            return genomes, fitness, feasible, jax.vmap(self._contact_layout_row)(genomes)
        return jax.jit(members)

    def members(self, state: EvolutionState) -> tuple[jax.Array, ...]:
        """``(genomes [M, D], fitness [M], feasible [M], contact layouts [M, 4 F])`` of every
        member of ``state``'s population and its best (:func:`state_members`, with
        :meth:`contact_layouts`), as device arrays: one compiled call, dispatched without
        waiting, so the device computes it in turn with the search's own calls."""
        return self._members_program(state)

    def contact_layouts(self, genomes) -> np.ndarray:
        """``[N, 4 F]`` the flat contact layouts
        (:meth:`~jaxgrasp.problem.GraspProblem.contact_layout`) of flat genomes ``[N, D]``
        with the bound object, as host arrays. The rows are padded to a power of two, so an
        archive that grows from chunk to chunk compiles a few programs, not one per size."""
        flat = np.asarray(genomes, np.float32)
        n = flat.shape[0]
        if n == 0:
            return np.zeros((0, 4 * self.problem.genome_shape[0]), np.float32)
        flat = flat.reshape(n, -1)
        padded = np.zeros((max(1, 1 << (n - 1).bit_length()), flat.shape[1]), np.float32)
        padded[:n] = flat
        return np.asarray(self._layouts(jnp.asarray(padded)))[:n]

    def compile_run(self, key: jax.Array, num_generations: int | None = None, *args,
                    state: EvolutionState | None = None) -> Callable:
        """:meth:`GeneticSearch.compile_run`, ``num_generations`` checked as in :meth:`run`."""
        return super().compile_run(key, self.check_generations(num_generations, state),
                                   *args, state=state)


# -- restarts: the best of K independent searches --------------------------------------------
def restart_keys(key: jax.Array, restarts: int) -> jax.Array:
    """``[restarts]`` PRNG keys, one per independent search.

    The first is ``key`` itself, so the best of K includes the single search of ``key``; the
    others are ``split(fold_in(key, 2**31 - 1), restarts - 1)``, a stream the engine never
    draws from ``key`` (it splits it in two and folds generation numbers into the halves).
    """
    if restarts == 1:
        return key[None]
    others = jax.random.split(jax.random.fold_in(key, 2**31 - 1), restarts - 1)
    return jnp.concatenate([key[None], others])


def init_restarts(search: GeneticSearch, keys: jax.Array) -> EvolutionState:
    """The batched initial state of the searches of ``keys [K]``: each the state that
    ``search.run(keys[i], ...)`` starts from (``init(split(keys[i])[0])``)."""
    init_keys = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
    return jax.vmap(search.init, in_axes=(0,) + (None,) * len(search.fitness_args))(
        init_keys, *search.fitness_args)


def run_restarts(search: GeneticSearch, key: jax.Array, restarts: int,
                 num_generations: int | None = None, *,
                 state: EvolutionState | None = None) -> RunResult:
    """``restarts`` independent searches of :func:`restart_keys` ``(key, restarts)`` in one
    :func:`~jaxgrasp.evolve.run_batch` call, on the search's bound problem data.

    ``num_generations`` is checked as :meth:`GraspSearch.run` checks it (it is required for
    a plain ``GeneticSearch``); ``state`` a batched state to continue. Every leaf of the
    result has a leading ``[restarts]`` axis; :func:`best_restart` picks the winner.
    """
    if isinstance(search, GraspSearch):
        num_generations = search.check_generations(num_generations, state)
    elif num_generations is None:
        raise ValueError("num_generations is needed for a plain GeneticSearch")
    return evolve.run_batch(search, restart_keys(key, restarts), *search.fitness_args,
                            num_generations=num_generations, in_axes=None, state=state)


def restart_state(state: EvolutionState, i: int) -> EvolutionState:
    """Restart ``i`` of a batched state (an ordinary single-search state)."""
    return jax.tree_util.tree_map(lambda x: x[i], state)


def restart_ranking(search: GeneticSearch, state) -> list[int]:
    """The restarts of a batched state, best first, in the engine's ranking
    (``GeneticSearch.rank``: feasible first, then the better best fitness; NaN as infeasible;
    ties to the lower index)."""
    return [int(i) for i in search.rank(state.best_fitness, state.best_feasible)]


def best_restart(search: GeneticSearch, state) -> int:
    """The winning restart of a batched state in the engine's ranking
    (``GeneticSearch.best_index``)."""
    return int(search.best_index(state.best_fitness, state.best_feasible))


def pick_held(search: GeneticSearch, best_fitness, best_feasible, held) -> int:
    """The best restart, in the engine's ranking, whose grasp held (``held [K]`` bool); the
    engine's best when none did."""
    order = [int(i) for i in search.rank(best_fitness, best_feasible)]
    return next((i for i in order if held[i]), order[0])


def physics_pick(hand, obj, search: GeneticSearch, state,
                 processes: int | None = None, config=None) -> tuple[int, list[bool]]:
    """``(winner, held)``: the MuJoCo hold test (:func:`jaxgrasp.physics.validate_many`,
    ``config`` a ``ValidationConfig``, default: the default settings) of every restart's
    best grasp, ``held [K]`` bool, and the best restart in the engine's ranking that holds
    (the engine's best when none does). Needs mujoco."""
    from jaxgrasp.physics import validate_many

    k = int(state.best_fitness.shape[0])
    genomes = [search.genome(restart_state(state, i).best_genome) for i in range(k)]
    problem = getattr(search, "problem", None)
    jobs = []
    for g in genomes:  # each grasp as its hand sees the object (a free wrist moves it)
        q, seen = problem.pose(g, obj) if problem is not None else (g, obj)
        jobs.append((hand, seen, q))
    results = validate_many(jobs, processes=processes, config=config)
    held = [bool(r.success) for r in results]
    return pick_held(search, state.best_fitness, state.best_feasible, held), held


def state_members(state: EvolutionState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(genomes [N, D], fitness [N], feasible [N])``: every member of ``state``'s
    population and its best (a batched state of restarts: all of theirs), as host arrays."""
    return tuple(np.asarray(x) for x in _member_rows(state))


def _member_rows(state: EvolutionState) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`state_members` as JAX arrays (traceable)."""
    d = state.population.shape[-1]
    rows = lambda x, best, *row: jnp.concatenate([jnp.reshape(x, (-1, *row)),  # noqa: E731
                                                  jnp.reshape(best, (-1, *row))])
    return (rows(state.population, state.best_genome, d),
            rows(state.fitness, state.best_fitness), rows(state.feasible, state.best_feasible))


def archive_state(search: GraspSearch, archive, state: EvolutionState, capacity: int,
                  min_distance: float = 0.2, members=None):
    """``archive`` (:class:`jaxgrasp.candidates.Archive`; None: an empty one) with the members
    of ``state`` merged in (:func:`jaxgrasp.candidates.archive_update`), distinct by their
    contact layouts (:meth:`GraspSearch.contact_layouts`,
    :func:`jaxgrasp.candidates.layout_distance`; ``min_distance`` in inches).  Only grasps
    with at least one fingertip touching the object are kept
    (:func:`jaxgrasp.candidates.touches`): one that touches nothing is no grasp, and the
    hold test would only spend time on it. ``members``: ``state``'s
    :meth:`GraspSearch.members` if already computed (host or device arrays)."""
    from jaxgrasp.candidates import (
        archive_update,
        empty_archive,
        layout_distance,
        touches,
    )

    genomes, fitness, feasible, layouts = jax.device_get(
        search.members(state) if members is None else members)
    if archive is None:
        archive = empty_archive(genomes.shape[-1])
    return archive_update(archive, genomes, fitness, feasible, capacity, min_distance,
                          describe=search.contact_layouts, distance=layout_distance,
                          admit=touches, descriptors=layouts)


def candidate_grasps(search: GraspSearch, state: EvolutionState, k: int,
                     min_distance: float = 0.2, validate: bool = True,
                     processes: int | None = None, config=None,
                     archive=None, pool=None) -> list[dict]:
    """The best ``k`` distinct grasps of a search that touch the object (at least one
    fingertip), each checked in MuJoCo: a list of dicts (fewer than ``k``, or none, when fewer
    distinct grasps touch), best first in the engine's ranking.

    The members of ``state``'s population (a batched state of restarts: all their
    populations, and every restart's best) and of ``archive`` (the distinct grasps kept
    during the run, :func:`archive_state`) are ranked as the engine ranks and taken greedily
    when farther than ``min_distance`` (in) from every one taken
    (:func:`jaxgrasp.candidates.distinct_top_k` over the contact layouts,
    :func:`jaxgrasp.candidates.layout_distance`: other fingers touching, or a touching
    fingertip elsewhere on the object by more than ``min_distance``).  Each dict:
    ``genome`` (the pytree), ``rank``, the problem's ``report`` of it, its ``layout``
    ``[F, 4]`` (:meth:`~jaxgrasp.problem.GraspProblem.contact_layout`), and with ``validate``
    the hold test's ``physics`` (:func:`jaxgrasp.physics.validate_many`, a process per CPU
    core, or on ``pool``, a :func:`jaxgrasp.physics.validation_pool` kept across calls;
    ``config`` a ``ValidationConfig``) and ``holds``.
    """
    problem = search.problem
    chosen = archive_state(search, archive, state, k, min_distance)  # the archive's rule
    layouts = search.contact_layouts(chosen.genomes).reshape(len(chosen.fitness),
                                                             problem.hand.num_fingers, 4)
    genomes = [search.genome(jnp.asarray(flat, jnp.float32)) for flat in chosen.genomes]
    out = [{"rank": rank, "genome": genome, "report": report, "layout": layout}
           for rank, (genome, report, layout) in enumerate(zip(
               genomes, problem.reports(genomes), layouts, strict=True))]
    if validate and out:
        from jaxgrasp.physics import validate_many

        set_verdicts(out, validate_many(hold_jobs(problem, out), processes=processes,
                                        config=config, pool=pool))
    return out


def hold_jobs(problem, candidates: list[dict]) -> list[tuple]:
    """``(hand, object as the hand sees it, q [F, J])`` of each of :func:`candidate_grasps`'
    ``candidates`` (made with ``validate=False``): the grasps of
    :func:`jaxgrasp.physics.validate_many` (or ``validate_async``)."""
    jobs = []
    for c in candidates:
        q, seen = problem.pose(c["genome"])
        jobs.append((problem.hand, seen, np.asarray(q)))
    return jobs


def set_verdicts(candidates: list[dict], results) -> list[dict]:
    """``candidates`` with the hold tests' ``results`` (one ``ValidationResult`` each, in
    order) as their ``physics`` and ``holds``, as :func:`candidate_grasps` gives them."""
    for c, res in zip(candidates, results, strict=True):
        c["physics"] = res.to_dict()
        c["holds"] = bool(res.success)
    return candidates


#: Grasps an archive keeps per candidate asked for: room to pick ``k`` distinct ones that hold.
ARCHIVE_PER_CANDIDATE = 4

#: Generations between two merges of the population into the archive (and the first merge at
#: the initial population, the last at the end of the schedule): a population replaces the
#: distinct grasps it passes within tens of generations, so a sparser archive misses them.
ARCHIVE_EVERY = 10


def archive_due(generation: int, total: int, every: int = ARCHIVE_EVERY) -> bool:
    """Whether the population at ``generation`` (of a schedule of ``total``) is merged into
    the archive: every ``every`` generations from 0, and at the end."""
    return generation % every == 0 or generation == total


def run_archived(search: GraspSearch, key: jax.Array, chunk: int, k: int,
                 min_distance: float = 0.2, restarts: int = 1, every: int = ARCHIVE_EVERY):
    """The whole schedule of ``search`` with the population merged into an archive of
    ``ARCHIVE_PER_CANDIDATE * k`` distinct grasps every ``every`` generations
    (:func:`run_chunks_archived`): ``(final state, archive)``, for :func:`candidate_grasps`."""
    last = collections.deque(run_chunks_archived(search, key, chunk, k, min_distance,
                                                 restarts=restarts, every=every), maxlen=1)
    state, _, archive = last[0]
    return state, archive


def run_chunks_archived(search: GraspSearch, key: jax.Array, chunk: int, k: int,
                        min_distance: float = 0.2, *, restarts: int = 1,
                        state: EvolutionState | None = None, archive=None,
                        executor: Executor | None = None, every: int = ARCHIVE_EVERY
                        ) -> Iterator[tuple[EvolutionState, History | None, object]]:
    """:func:`run_chunks` with an archive of distinct grasps: ``(state, history, archive)``
    after each compiled call.  With ``k > 0`` the calls run ``gcd(chunk, every)`` generations
    and the population is merged into ``archive`` (:func:`archive_state`, capacity
    ``ARCHIVE_PER_CANDIDATE * k``) where :func:`archive_due`, so the archive, like the search,
    is the same for any ``chunk``; with ``k = 0`` the calls run ``chunk`` generations and the
    archive stays as given."""
    # Pipelined: the next call is dispatched before a state is handed out, and a due state's
    # members (and their contact layouts) are computed on the device right before it, so the
    # host merges them into the archive while the device runs the next generations.
    step, total = (math.gcd(chunk, every) if k else chunk), search.generations
    start, advance = _chunk_programs(search, key, step, restarts, state, executor)
    history, fresh = None, state is None  # a given state was merged before it was kept
    if fresh:
        state = start()
    done = int(np.max(state.generation))
    due = search.members(state) if k and fresh and archive_due(done, total, every) else None
    while True:
        n, stop = min(step, total - done), None
        try:
            result = advance(state, n) if n > 0 else None  # dispatched, not waited for
        except KeyboardInterrupt as e:  # the state already finished is still handed out
            result, stop = None, e
        if due is not None:
            archive = archive_state(search, archive, state, ARCHIVE_PER_CANDIDATE * k,
                                    min_distance, members=jax.device_get(due))
        if fresh or history is not None:
            yield jax.block_until_ready(state), history, archive
        if stop is not None:
            raise stop
        if result is None:
            return
        state, history, done = result.state, result.history, done + n
        due = search.members(state) if k and archive_due(done, total, every) else None


# -- runs in chunks ----------------------------------------------------------------------------
def run_chunks(search: GraspSearch, key: jax.Array, chunk: int, *, restarts: int = 1,
               state: EvolutionState | None = None,
               executor: Executor | None = None
               ) -> Iterator[tuple[EvolutionState, History | None]]:
    """Run the whole schedule of ``search`` in chunks of ``chunk`` generations, yielding
    ``(state, history)`` after each (``history`` of the chunk, ``[n]`` or ``[K, n]``
    leaves), and ``(state, None)`` first after the initialisation; the results do not
    depend on ``chunk``. Between two chunks the caller may stop (checkpoints, Ctrl-C) and
    later continue from a yielded ``state``; the next chunk is dispatched before a state is
    yielded, so the device computes it while the caller works (:func:`run_chunks_archived`
    with no archive). A ``KeyboardInterrupt`` while dispatching comes after the finished
    state is yielded.

    ``restarts`` K > 1: the searches of :func:`restart_keys` ``(key, K)`` advance together
    (:func:`run_restarts`). ``state``: a state to continue (batched for K > 1).
    ``executor``: with one restart, the programs (initialisation, one per chunk length)
    compile ahead of time in its threads from the first ``next()`` on, side by side (XLA
    compiles with Python's GIL released); default: each when first needed.
    """
    for state, history, _ in run_chunks_archived(  # noqa: B020
            search, key, chunk, 0, restarts=restarts, state=state, executor=executor):
        yield state, history


def _shapes(tree) -> tuple:
    """A hashable description of ``tree``'s structure, shapes and dtypes (arrays or
    ``jax.ShapeDtypeStruct`` leaves)."""
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((tuple(np.shape(x)), str(x.dtype)) for x in leaves)


def _chunk_programs(search: GraspSearch, key: jax.Array, chunk: int, restarts: int,
                    state: EvolutionState | None, executor: Executor | None
                    ) -> tuple[Callable, Callable]:
    """``(start() -> state, advance(state, n) -> RunResult)`` of :func:`run_chunks`; they
    dispatch their calls without waiting for them."""
    total = search.generations
    if restarts == 1:
        key_init = jax.random.split(key)[0]

        def ahead(make):
            return functools.cache(make) if executor is None else executor.submit(make).result

        if state is None:  # lowered here: its output shapes are the loop's input
            lowered = search._kept(("init", _shapes(key_init)),
                                  functools.partial(search.lower_init, key_init))()
            init = ahead(search._kept(("init compiled", _shapes(key_init)), lowered.compile))
            shapes, first = lowered.out_info, 0
        else:
            init, shapes, first = None, state, int(state.generation)
        lengths = {min(chunk, total - d) for d in range(first, total, chunk)}
        programs = {n: ahead(search._kept(("run", n, _shapes((key, shapes))), functools.partial(
            search.compile_run, key, n, state=shapes))) for n in lengths}

        def start():
            return init()(key_init, *search.fitness_args)

        def advance(state, n):
            return programs[n]()(key, state)
    else:
        def start():
            return init_restarts(search, restart_keys(key, restarts))

        def advance(state, n):
            return run_restarts(search, key, restarts, n, state=state)

    return start, advance
