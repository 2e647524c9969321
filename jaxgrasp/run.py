"""``python -m jaxgrasp.run``: evolve a grasp of a box, print a summary, write the results.

With no arguments it runs the paper's Example 1 (a long box standing upright in the hand) at
the paper's parameters (population 400, 5000 generations). See ``--help`` and the README.

Exit status: 0 on success, 2 on bad input (one line on stderr), 130 when interrupted (a
checkpoint is left in ``--out`` or ``./jaxgrasp-interrupted`` with the command to resume).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import csv
import functools
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

from jaxgrasp.config import (
    OBJECTIVES,
    PRESETS,
    ConfigError,
    RunConfig,
    load_toml,
    objective_weights,
    resolve,
)

INTERRUPT_DIR = "jaxgrasp-interrupted"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not usage + traceback
        raise ConfigError(message)


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m jaxgrasp.run",
                description="Evolve a grasp of a box for a multi-fingered hand (inches, degrees).")
    p.add_argument("--preset", choices=None, help=f"one of: {', '.join(PRESETS)} "
                   "(default long-vertical, the paper's Example 1)")
    p.add_argument("--config", metavar="FILE", help="TOML settings file; flags override it")
    p.add_argument("--hand", help="hand name (default salisbury)")
    p.add_argument("--size", nargs=3, type=float, metavar=("LX", "LY", "LZ"),
                   help="box side lengths, in")
    p.add_argument("--position", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="box centre in the hand frame, in")
    p.add_argument("--euler", nargs=3, type=float, metavar=("RX", "RY", "RZ"),
                   help="box orientation, XYZ Euler angles in degrees")
    p.add_argument("--population", type=int, help="population size (default 400)")
    p.add_argument("--generations", type=int, help="generations (default 5000)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--restarts", type=int, metavar="K",
                   help="independent searches, run together; the best is reported (default 1)")
    p.add_argument("--pick", choices=None, metavar="fitness|physics",
                   help="which restart is reported: the best fitness (default) or the best "
                   "that holds in the MuJoCo hold test (needs --restarts K > 1 and mujoco)")
    p.add_argument("--objective", help=f"base weights: {', '.join(OBJECTIVES)} (default paper)")
    p.add_argument("--weights", nargs="+", metavar="NAME=VALUE", help="override single weights")
    p.add_argument("--sphere-radius", type=float, help="virtual-sphere radius, in (default 0.375)")
    p.add_argument("--max-penetration", type=float,
                   help="largest fingertip penetration into the object, in (default 0.05)")
    p.add_argument("--chunk", type=int, help="generations per progress/checkpoint step (250)")
    p.add_argument("--out", metavar="DIR", help="write result.json, history.csv, grasp.png, "
                   "convergence.png and checkpoint.npz here")
    p.add_argument("--resume", metavar="DIR", help="continue the interrupted run saved in DIR")
    p.add_argument("--validate", action="store_true",
                   help="also test the best grasp in MuJoCo physics (needs mujoco)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG pictures")
    bar = p.add_mutually_exclusive_group()
    bar.add_argument("--progress", action="store_true", default=None,
                     help="show a progress bar (default: when stderr is a terminal)")
    bar.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--compile-threads", type=int, metavar="N", default=default_compile_threads(),
                   help="threads that compile the programs ahead, side by side (default 3, "
                   "2 on a machine of 2 cores or fewer; 0: each when first needed)")
    cache = p.add_mutually_exclusive_group()
    cache.add_argument("--cache-dir", metavar="DIR",
                       help="persistent XLA compilation cache (default $JAXGRASP_CACHE_DIR, else "
                       "~/.cache/jaxgrasp/xla; a repeated run then skips most compilation)")
    cache.add_argument("--no-cache", action="store_true",
                       help="compile everything afresh, write no cache")
    return p


def default_compile_threads() -> int:
    """3 (the report and the search's initialisation and loop at once), 2 on <= 2 cores."""
    return 3 if (os.cpu_count() or 1) > 2 else 2


def default_cache_dir() -> str:
    """``$JAXGRASP_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxgrasp/xla`` (``~/.cache/...``)."""
    if os.environ.get("JAXGRASP_CACHE_DIR"):
        return os.environ["JAXGRASP_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxgrasp", "xla")


def use_compilation_cache(directory: str | None) -> str | None:
    """Point JAX's persistent compilation cache at ``directory`` (``None``: leave it off) unless
    one is configured already (``JAX_COMPILATION_CACHE_DIR``); returns the directory in use.

    JAX keys each entry by the program, the compiler options and the jax/XLA versions, and
    caches only programs that took at least a second to compile (the search, the report, the
    quality metrics: about 2 MB for the default run; nothing is deleted: JAX's size cap needs
    the ``filelock`` package); a directory that cannot be made leaves the cache off."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current or directory is None:
        return current or None
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", directory)
    return directory


def _parse_weights(items) -> dict | None:
    if not items:
        return None
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--weights expects NAME=VALUE, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--weights {name}: {value!r} is not a number") from None
    return out


def config_from_args(args) -> RunConfig:
    from jaxgrasp import fitness

    toml = load_toml(args.config) if args.config else {}
    weights = dict(toml.get("weights") or {})
    weights.update(_parse_weights(args.weights) or {})
    toml.pop("weights", None)
    flags = dict(preset=args.preset, hand=args.hand, objective=args.objective,
                 size=tuple(args.size) if args.size else None,
                 position=tuple(args.position) if args.position else None,
                 euler=tuple(args.euler) if args.euler else None,
                 sphere_radius=args.sphere_radius, max_penetration=args.max_penetration,
                 weights=weights or None,
                 search=dict(population=args.population, generations=args.generations,
                             seed=args.seed, chunk=args.chunk, restarts=args.restarts,
                             pick=args.pick))
    return resolve(toml=toml, flags=flags, valid_weights=set(fitness.TERMS))


# ---------------------------------------------------------------------------------------------
def build(cfg: RunConfig, thick_box: bool | None = None):
    """``(problem, box, search)`` for a validated config.

    ``thick_box``: the :class:`~jaxgrasp.fitness.FitnessParams` promise that every box the
    search will see has half extents >= the sphere radius (default: whether the config's box
    has); pass False to search other boxes with the same ``search``.
    """
    import jax.numpy as jnp
    import optax

    from jaxgrasp.evolve import GeneticSearch
    from jaxgrasp.fitness import FitnessParams
    from jaxgrasp.hands import get_hand
    from jaxgrasp.objects import Box
    from jaxgrasp.problem import GraspProblem

    hand = get_hand(cfg.hand)
    thick = min(cfg.size) / 2.0 >= cfg.sphere_radius if thick_box is None else bool(thick_box)
    try:
        problem = GraspProblem(
            hand=hand,
            params=FitnessParams(sphere_radius=jnp.float32(cfg.sphere_radius),
                                 max_penetration=jnp.float32(cfg.max_penetration),
                                 thick_box=thick),
            weights=objective_weights(cfg.objective, cfg.weights))
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None
    box = Box(size=cfg.size, position=cfg.position, rotation=cfg.rotation())
    s = cfg.search
    steps = max(s.generations, 1)
    scale = optax.exponential_decay(s.mutation_scale, steps,
                                    s.mutation_scale_final / s.mutation_scale)
    search = GeneticSearch(
        problem.fitness, problem.lower, problem.upper, population_size=s.population,
        maximize=True, num_elites=s.num_elites, tournament_size=s.tournament_size,
        crossover=s.crossover, crossover_rate=s.crossover_rate,
        crossover_groups=s.crossover_groups, mutation=s.mutation,
        mutation_rate=s.mutation_rate, mutation_scale=scale, bounds=s.bounds)
    return problem, box, search


class _Progress:
    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled, self.start = total, enabled, time.perf_counter()

    def update(self, done: int, best: float):
        if not self.enabled:
            return
        width = 30
        filled = int(width * done / max(self.total, 1))
        elapsed = time.perf_counter() - self.start
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{self.total} "
                         f"generations  best {best:.4f}  {elapsed:.1f} s")
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


def _atomic_write(path: str, text: str):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def save_checkpoint(directory: str, cfg: RunConfig, state, history: dict, wall: float):
    import numpy as np

    from jaxgrasp.evolve import save_state

    os.makedirs(directory, exist_ok=True)
    save_state(os.path.join(directory, "checkpoint.npz"), state)
    tmp = os.path.join(directory, "history.npz.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in history.items()}, wall=wall)
    os.replace(tmp, os.path.join(directory, "history.npz"))
    _atomic_write(os.path.join(directory, "run_config.json"),
                  json.dumps(cfg.to_dict(), indent=2))


def restart_keys(seed: int, restarts: int):
    """``[restarts]`` PRNG keys, one per independent search.  The first is ``key(seed)`` (what
    ``--seed`` has always meant), so the best of K includes the single search of that seed;
    the others are ``split(fold_in(key(seed), 2**31 - 1), restarts - 1)`` (a stream the engine
    never draws from ``key(seed)``: it splits it in two and folds generation numbers into
    the halves)."""
    import jax
    import jax.numpy as jnp

    key = jax.random.key(seed)
    if restarts == 1:
        return key[None]
    others = jax.random.split(jax.random.fold_in(key, 2**31 - 1), restarts - 1)
    return jnp.concatenate([key[None], others])


def is_batched(state) -> bool:
    """Whether ``state`` holds several restarts (every leaf with a leading ``[K]`` axis)."""
    return state.population.ndim == 3


def best_restart(search, state) -> int:
    """The winning restart of a batched state: the engine's ranking (feasible first, then the
    best fitness so far; ties to the first restart), see ``GeneticSearch.best_index``."""
    return int(search.best_index(state.best_fitness, state.best_feasible))


def restart_ranking(search, state) -> list[int]:
    """The restarts of a batched state, best first, in the engine's ranking
    (``GeneticSearch.rank``: feasible first, then the better best fitness; NaN as infeasible;
    ties to the lower index)."""
    return [int(i) for i in search.rank(state.best_fitness, state.best_feasible)]


def physics_pick(hand, box, search, state, processes: int | None = None):
    """``(winner, held)``: the hold test (:func:`jaxgrasp.physics.validate_many`, default
    settings) of every restart's best grasp, ``held [K]`` bool, and the best restart in the
    engine's ranking that holds (the engine's best when none does)."""
    from jaxgrasp.physics import validate_many

    k = int(state.best_fitness.shape[0])
    genomes = [search.genome(restart_state(state, i).best_genome) for i in range(k)]
    results = validate_many([(hand, box, q) for q in genomes], processes=processes)
    held = [bool(r.success) for r in results]
    return pick_held(search, state.best_fitness, state.best_feasible, held), held


def pick_held(search, best_fitness, best_feasible, held) -> int:
    """The best restart, in the engine's ranking (``GeneticSearch.rank``), whose grasp held
    (``held [K]`` bool); the engine's best when none did."""
    order = [int(i) for i in search.rank(best_fitness, best_feasible)]
    return next((i for i in order if held[i]), order[0])


def restart_state(state, i: int):
    """Restart ``i`` of a batched state (an ordinary single-search state)."""
    import jax

    return jax.tree_util.tree_map(lambda x: x[i], state)


def restart_history(history: dict, i: int, restarts: int) -> dict:
    """Restart ``i``'s columns of a restarts history (each entry per generation a ``[K]`` row)."""
    import numpy as np

    return {k: np.asarray(v, float).reshape(-1, restarts)[:, i].tolist()
            for k, v in history.items()}


def load_checkpoint(directory: str):
    import numpy as np

    from jaxgrasp.evolve import load_state

    try:
        with open(os.path.join(directory, "run_config.json")) as f:
            cfg = RunConfig.from_dict(json.load(f))
        state = load_state(os.path.join(directory, "checkpoint.npz"))
        with np.load(os.path.join(directory, "history.npz")) as h:
            history = {k: list(h[k]) for k in ("best", "mean", "feasible_fraction")}
            wall = float(h["wall"])
    except FileNotFoundError as e:
        raise ConfigError(f"--resume {directory}: no checkpoint there ({e.filename})") from None
    except (ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise ConfigError(f"--resume {directory}: unreadable checkpoint ({e})") from None
    k = cfg.search.restarts
    if is_batched(state) != (k > 1) or (k > 1 and state.population.shape[0] != k):
        raise ConfigError(f"--resume {directory}: unreadable checkpoint (its state does not hold "
                          f"the {k} restart(s) of run_config.json)")
    return cfg, state, history, wall


class _StopOnInterrupt:
    """The first Ctrl-C (SIGINT) asks the search loop to stop after the chunk in progress (a
    KeyboardInterrupt raised at an arbitrary point could leave a lock of the runtime held);
    a second one interrupts at once. Outside the main thread it does nothing."""

    def __init__(self):
        self.requested = False
        self._previous = None
        # (a process started with SIGINT ignored, e.g. a background job, keeps ignoring it)
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN):
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\nstopping after this chunk of generations (Ctrl-C again to stop now)",
              file=sys.stderr, flush=True)

    def restore(self):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


def compile_ahead(pool, make: Callable[[], Callable]) -> Callable[[], Callable]:
    """A getter of the program that ``make()`` compiles: compiled from now on in a thread of
    ``pool`` (a ``ThreadPoolExecutor``), or at the first call where ``pool`` is None. XLA
    compiles with Python's GIL released, so the CLI's programs compile side by side, and the
    report's while the search runs (on the 2-core CPU the default job's whole process took a
    fifth less time, benchmarks/RESULTS.md)."""
    return functools.cache(make) if pool is None else pool.submit(make).result


def search_keys(cfg: RunConfig):
    """``(key, init key)`` of the single search (``restarts`` 1): ``key(seed)`` and the
    initialisation key ``run`` derives from it."""
    import jax

    key = jax.random.key(cfg.search.seed)
    return key, jax.random.split(key)[0]


def search_programs(cfg: RunConfig, search, box, state=None, pool=None) -> tuple:
    """The compiled programs of the single search's loop: ``(init, {chunk length: run})``,
    getters (:func:`compile_ahead`, compiled in ``pool`` if given); ``init`` is None when
    the loop starts from ``state``. Every chunk length the loop will run gets one (at most
    two: the chunk and a remainder)."""
    s = cfg.search
    key, init_key = search_keys(cfg)
    if state is None:  # lowered here: its output shapes are the loop's input
        lowered = search.lower_init(init_key, box)
        init, shapes, first = compile_ahead(pool, lowered.compile), lowered.out_info, 0
    else:
        init, shapes, first = None, state, int(state.generation)
    lengths = {min(s.chunk, s.generations - d) for d in range(first, s.generations, s.chunk)}
    return init, {n: compile_ahead(pool, functools.partial(search.compile_run, key, n, box,
                                                           state=shapes)) for n in lengths}


def search_loop(cfg: RunConfig, search, box, *, state=None, history=None, progress=False,
                checkpoint_dir=None, wall_before=0.0, programs=None):
    """Run the GA in chunks of ``cfg.search.chunk`` generations (results do not depend on it).

    With ``restarts`` K > 1 the K searches (keys :func:`restart_keys`) advance together, each
    chunk one ``run_batch`` call continuing the batched state; the history then holds, per
    generation, a row of K values. ``programs``: a single search's
    :func:`search_programs` (default: compiled as they are needed).

    Returns ``(state, history dict, wall seconds, interrupted)``; ``state`` is None if a
    second Ctrl-C interrupted the initialisation.
    """
    import jax
    import numpy as np

    from jaxgrasp import evolve

    s = cfg.search
    history = history or {"best": [], "mean": [], "feasible_fraction": []}
    t0 = time.perf_counter()
    if s.restarts == 1:
        key, init_key = search_keys(cfg)
        init, chunks = programs or search_programs(cfg, search, box, state)

        def start():
            return init()(init_key, box)

        def advance(state, n):
            return chunks[n]()(key, state, box)

        def best(state):
            return float(state.best_fitness)
    else:
        keys = restart_keys(s.seed, s.restarts)

        def start():  # each restart's init key is the one run() would use
            init_keys = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
            return jax.vmap(search.init, in_axes=(0, None))(init_keys, box)

        def advance(state, n):
            return evolve.run_batch(search, keys, box, num_generations=n, in_axes=None,
                                    state=state)

        def best(state):
            return float(state.best_fitness[best_restart(search, state)])
    bar = _Progress(s.generations, progress)
    interrupted = False
    stop = _StopOnInterrupt()
    try:
        if state is None:  # a first Ctrl-C now stops before the first chunk (generation 0 saved)
            state = start()
        done = int(np.max(state.generation))
        while done < s.generations and not stop.requested:
            n = min(s.chunk, s.generations - done)
            res = advance(state, n)
            jax.block_until_ready(res.state)
            state = res.state
            for k in history:  # [n], or [K, n] for restarts: stored per generation
                history[k].extend(np.asarray(getattr(res.history, k)).T.tolist())
            done = int(np.max(state.generation))
            if checkpoint_dir:
                save_checkpoint(checkpoint_dir, cfg, state, history,
                                wall_before + time.perf_counter() - t0)
            bar.update(done, best(state))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stop.restore()
    interrupted = interrupted or stop.requested
    bar.close()
    return state, history, wall_before + time.perf_counter() - t0, interrupted


def report_program(problem, search, box, pool=None) -> Callable:
    """A getter of the compiled ``(q, box) -> report_values(problem, q, box)`` for ``search``'s
    genomes (:func:`compile_ahead`: in a thread of ``pool`` from now on, if given)."""
    import jax

    genome = jax.tree_util.tree_map(  # the engine's genomes: the bounds' structure, float32
        lambda a: jax.ShapeDtypeStruct(jax.numpy.shape(a), jax.numpy.float32), search.lower)
    program = jax.jit(lambda q, box: report_values(problem, q, box))
    return compile_ahead(pool, lambda: program.lower(genome, box).compile())


def report(cfg: RunConfig, problem, box, search, state, history, wall: float,
           restarts=None, program: Callable | None = None) -> dict:
    """The result.json dict of the best grasp in ``state`` (one search).

    ``restarts``: for ``restarts`` K > 1, the batched state of all K searches (``state`` and
    ``history`` are then the winner's); adds ``restarts``, ``best_restart`` and the
    per-restart best fitness, and counts every restart's evaluations. ``program``: the getter
    of :func:`report_program` (default: compiled now).
    """
    import jax
    import numpy as np

    import jaxgrasp

    q = search.genome(state.best_genome)
    ev, quality = (program or report_program(problem, search, box))()(q, box)
    kin = ev["kinematics"]
    comps = {k: float(v) for k, v in ev["components"].items()}
    weights = dict(problem.weights)
    evaluations = int(state.evaluations if restarts is None else np.sum(restarts.evaluations))
    result = {
        "jaxgrasp_version": jaxgrasp.__version__,
        "jax_version": jax.__version__,
        "device": str(jax.devices()[0].device_kind),
        "preset": cfg.preset,
        "hand": cfg.hand,
        "joint_angles": np.asarray(q, float).tolist(),
        "fingertips": np.asarray(kin.fingertips, float).tolist(),
        "distal_directions": np.asarray(kin.distal_directions, float).tolist(),
        "fingertip_radius": float(problem.hand.fingertip_radius),
        "sphere_radius": cfg.sphere_radius,
        "max_penetration": cfg.max_penetration,
        "object": {"type": "box", "size": list(cfg.size), "position": list(cfg.position),
                   "euler_deg": list(cfg.euler),
                   "rotation": np.asarray(cfg.rotation(), float).tolist()},
        "fitness": float(ev["fitness"]),
        "components": comps,
        "weights": weights,
        "feasible": bool(ev["feasible"]) and bool(state.best_feasible),
        "rules": {k: bool(v) for k, v in ev["rules"].items()},
        "quality": {k: (bool(v) if v.dtype == bool else float(v) if v.ndim == 0 else
                        np.asarray(v).tolist()) for k, v in quality.items()},
        "population": cfg.search.population,
        "generations": int(state.generation),
        "seed": cfg.search.seed,
        "search": cfg.search.to_dict(),
        "objective": cfg.objective,
        "evaluations": evaluations,
        "wall_time_s": wall,
        "evaluations_per_s": evaluations / wall if wall > 0 else None,
        "history_final": {k: (v[-1] if v else None) for k, v in history.items()},
    }
    if restarts is not None:
        fit = np.asarray(restarts.best_fitness, float)
        result.update(
            restarts=int(fit.shape[0]), best_restart=best_restart(search, restarts),
            restart_best_fitness=[float(v) if np.isfinite(v) else None for v in fit],
            restart_best_feasible=np.asarray(restarts.best_feasible, bool).tolist())
    return result


def report_values(problem, q, box) -> tuple[dict, dict]:
    """``(problem.evaluate(q, box), grasp_quality(problem, q, box))``, jit-able: the report
    compiles as one program, so that what the two share (kinematics, contacts) compiles once
    (1.8 s less than two programs on the 2-core CPU, benchmarks/RESULTS.md)."""
    return problem.evaluate(q, box), grasp_quality(problem, q, box)


def grasp_quality(problem, q, box) -> dict:
    """Literature metrics of one grasp at full accuracy (jaxgrasp.metrics defaults).

    ``epsilon``: signed Ferrari-Canny Q1 of the fingertip contacts (box-centre reference,
    torque scale = box half-diagonal); ``force_closure``; ``grasp_isotropy``: least singular
    value of the grasp matrix; ``fingers_touching``: fingertips touching the box.
    """
    import jax.numpy as jnp

    from jaxgrasp import fitness, metrics

    ctx = problem.context(q, box)
    points, normals, active, model = metrics.grasp_contacts(ctx)
    q1 = metrics.epsilon_quality(points, normals, box.position, model, mask=active)
    return {
        "epsilon": q1,
        "force_closure": metrics.force_closure(points, normals, box.position, model,
                                               mask=active, q1=q1),
        "grasp_isotropy": metrics.grasp_isotropy_term(points, normals, active, box.position,
                                                      model),
        "fingers_touching": jnp.sum(active),
        "all_spheres_touch": fitness.all_spheres_touch(ctx),
    }


def summary(result: dict) -> str:
    lines = [f"jaxgrasp {result['jaxgrasp_version']}: {result['preset']} "
             f"(box {' x '.join(f'{v:g}' for v in result['object']['size'])} in), "
             f"population {result['population']}, {result['generations']} generations, "
             f"seed {result['seed']}",
             f"  fitness   {result['fitness']:.4f}   feasible: {result['feasible']}"]
    width = max([16] + [len(name) for name in result["components"]])
    for name, value in result["components"].items():
        w = result["weights"].get(name, 0.0)
        lines.append(f"  {name:<{width}} {value:10.4f}   x weight {w:g}")
    eps = result["evaluations_per_s"]
    qual = result.get("quality")
    if qual:
        lines.append(f"  quality: Q1 {qual['epsilon']:.4f}, force closure "
                     f"{'yes' if qual['force_closure'] else 'no'}, "
                     f"{qual['fingers_touching']} fingertips touching")
    if result.get("restarts"):
        fits = ", ".join("—" if v is None else f"{v:.4f}" for v in result["restart_best_fitness"])
        lines.append(f"  best of {result['restarts']} restarts: restart {result['best_restart']} "
                     f"(best fitness per restart: {fits})")
    if result.get("pick") == "physics":
        held = " ".join("held" if h else "failed" for h in result["restart_physics_success"])
        lines.append(f"  pick physics: restart {result['best_restart']} is the best that holds "
                     f"in the MuJoCo hold test (restarts: {held})"
                     if any(result["restart_physics_success"]) else
                     "  pick physics: no restart holds in the MuJoCo hold test; reporting the "
                     "best fitness")
    lines.append(f"  wall time {result['wall_time_s']:.2f} s (compilation included), "
                 f"{result['evaluations']} evaluations ({eps / 1e6:.2f} M/s)" if eps else "")
    return "\n".join(line for line in lines if line)


def write_outputs(directory: str, result: dict, history: dict, problem, box, search, state,
                  plots: bool = True):
    os.makedirs(directory, exist_ok=True)
    _atomic_write(os.path.join(directory, "result.json"), json.dumps(result, indent=2))
    tmp = os.path.join(directory, "history.csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["generation", "best", "mean", "feasible_fraction"])
        for i, row in enumerate(zip(history["best"], history["mean"],
                                    history["feasible_fraction"])):
            w.writerow([i + 1, *(f"{v:.7g}" for v in row)])
    os.replace(tmp, os.path.join(directory, "history.csv"))
    if plots:
        from jaxgrasp import viz

        q = search.genome(state.best_genome)
        title = (f"{result['preset']}: fitness {result['fitness']:.3f}"
                 f"{'' if result['feasible'] else ' (INFEASIBLE)'}")
        viz.plot_grasp(problem.hand, q, box, result["sphere_radius"], title=title,
                       components=result["components"],
                       path=os.path.join(directory, "grasp.png"))
        viz.plot_convergence(history, path=os.path.join(directory, "convergence.png"))


def main(argv=None) -> int:
    try:
        args = parser().parse_args(argv)
        if args.resume:
            cfg, state, history, wall = load_checkpoint(args.resume)
            out = args.out or args.resume
        else:
            cfg, state, history, wall = config_from_args(args), None, None, 0.0
            out = args.out
        if args.compile_threads < 0:
            raise ConfigError(f"compile-threads must be >= 0, got {args.compile_threads}")
        use_compilation_cache(None if args.no_cache else args.cache_dir or default_cache_dir())
        problem, box, search = build(cfg)
    except ConfigError as e:
        print(f"jaxgrasp.run: error: {e}", file=sys.stderr)
        return 2
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    # The programs compile side by side, the longest (the report's) first: on 2 cores it then
    # compiles beside the search's programs and their run (benchmarks/RESULTS.md)
    threads = args.compile_threads
    with (concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix="jaxgrasp-jit")
          if threads else contextlib.nullcontext()) as pool:
        program = report_program(problem, search, box, pool)
        programs = (search_programs(cfg, search, box, state, pool)
                    if cfg.search.restarts == 1 else None)
        state, history, wall, interrupted = search_loop(
            cfg, search, box, state=state, history=history, progress=progress,
            checkpoint_dir=out, wall_before=wall, programs=programs)
        if interrupted:
            if state is None:
                print("jaxgrasp.run: interrupted during the initialisation; nothing to save",
                      file=sys.stderr)
                return 130
            where = out or INTERRUPT_DIR
            save_checkpoint(where, cfg, state, history, wall)
            print(f"jaxgrasp.run: interrupted at generation {int(state.generation.max())}; "
                  f"checkpoint in {where}/. Resume with: python -m jaxgrasp.run --resume {where}",
                  file=sys.stderr)
            return 130
        restarts, held = None, None
        if cfg.search.restarts > 1:  # report, plot and write the winning restart
            restarts, w = state, best_restart(search, state)
            if cfg.search.pick == "physics":
                w, held = physics_pick(problem.hand, box, search, state)
            state = restart_state(state, w)
            history = restart_history(history, w, cfg.search.restarts)
        result = report(cfg, problem, box, search, state, history, wall, restarts=restarts,
                        program=program)
        if held is not None:
            result.update(pick="physics", best_restart=w, restart_physics_success=held)
        if args.validate:
            from jaxgrasp.validate import validate_result

            result["validation"] = validate_result(result)
        print(summary(result))
        if args.validate:
            v = result["validation"]
            print(f"  physics: {'HELD' if v['success'] else 'FAILED'} "
                  f"({sum(d['passed'] for d in v['directions'].values())}/6 directions, "
                  f"{v['fingers_in_contact']} fingers in contact, max penetration "
                  f"{v['max_penetration']:.3f} in = {25.4 * v['max_penetration']:.2f} mm)")
        if out:
            write_outputs(out, result, history, problem, box, search, state,
                          plots=not args.no_plots)
            print(f"  wrote {out}/result.json, history.csv"
                  f"{'' if args.no_plots else ', grasp.png, convergence.png'}")
        return 0


if __name__ == "__main__":
    sys.exit(main())
