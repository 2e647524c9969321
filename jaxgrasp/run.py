"""``python -m jaxgrasp.run``: evolve a grasp of an object, print a summary, write the results.

With no arguments it runs the paper's Example 1 (a long box standing upright in the hand) at
the paper's parameters (population 400, 5000 generations). See ``--help`` and the README.
The search itself is the library's (:func:`jaxgrasp.config.build`, :mod:`jaxgrasp.search`);
this module parses arguments, shows progress, handles Ctrl-C and writes files.

Exit status: 0 on success, 2 on bad input (one line on stderr), 130 when interrupted (a
checkpoint is left in ``--out`` or ``./jaxgrasp-interrupted`` with the command to resume).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import os
import signal
import sys
import threading
import time

from jaxgrasp import config
from jaxgrasp.config import PRESETS, ConfigError, RunConfig
from jaxgrasp.objectives import OBJECTIVES
from jaxgrasp.outputs import (
    load_archive,
    load_checkpoint,
    save_checkpoint,
    summary,
    write_outputs,
)

INTERRUPT_DIR = "jaxgrasp-interrupted"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not usage + traceback
        raise ConfigError(message)


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m jaxgrasp.run",
                description="Evolve a grasp of an object for a multi-fingered hand "
                "(inches, degrees).")
    add = p.add_argument
    add("--preset", help=f"{', '.join(PRESETS)} (default long-vertical, the paper's Example 1)")
    add("--config", metavar="FILE", help="TOML settings file; flags override it")
    add("--hand", help="salisbury (default), shadow, or an MJCF file (.xml)")
    add("--fingertips", nargs="+", metavar="NAME", help="the fingertips to use (geom, site or "
        "body names of the model; default every finger)")
    add("--object", help="box (default), sphere, cylinder, capsule, ellipsoid or mesh")
    add("--size", nargs=3, type=float, metavar=("LX", "LY", "LZ"),
        help="box side lengths or ellipsoid axis lengths, in")
    add("--radius", type=float, help="sphere, cylinder or capsule radius, in")
    add("--height", type=float, help="cylinder or capsule length (straight part), in")
    add("--mesh", metavar="PATH", help="mesh file (OBJ, STL, PLY; in metres)")
    add("--scale", type=float, help="mesh scale factor (default 1)")
    add("--position", nargs=3, type=float, metavar=("X", "Y", "Z"), help="object centre in the "
        "hand frame, in (default: the preset's; other hands and objects: where the hand reaches)")
    add("--euler", nargs=3, type=float, metavar=("RX", "RY", "RZ"),
        help="object orientation, XYZ Euler angles in degrees")
    add("--population", type=int, help="population size (default 400)")
    add("--generations", type=int, help="generations (default 5000)")
    add("--seed", type=int, help="random seed (default 0)")
    add("--restarts", type=int, metavar="K",
        help="independent searches, run together; the best is reported (default 1)")
    add("--pick", metavar="fitness|physics", help="the restart reported: the best (default) or "
        "the best that holds in the MuJoCo hold test (needs --restarts K > 1 and mujoco)")
    add("--wrist", metavar="fixed|free", help="fixed: the object at its given pose in the hand "
        "(default); free: the palm's pose is searched too")
    add("--candidates", type=int, metavar="K", help="report the best K distinct grasps, each "
        "hold-tested in MuJoCo; the best one that holds is the result (needs mujoco)")
    add("--candidate-distance", type=float, metavar="D", help="the least displacement of a "
        "touching fingertip between two candidates touching with the same fingers, in "
        "(default 0.2)")
    add("--squeeze", metavar="depth|balanced", help="the hold test's squeeze: every fingertip "
        "pushed 0.2 in towards the object (default), or the touching fingertips pressing with "
        "balanced forces (docs/physics.md)")
    add("--objective", help=f"base weights: {', '.join(OBJECTIVES)} (default paper)")
    add("--weights", nargs="+", metavar="NAME=VALUE", help="override single weights")
    add("--sphere-radius", type=float,
        help="virtual-sphere radius, in (default each fingertip's radius)")
    add("--max-penetration", type=float, help="largest fingertip penetration, in (default 0.05)")
    add("--chunk", type=int, help="generations per progress/checkpoint step (250)")
    add("--out", metavar="DIR", help="write the results (result.json, history, pictures) here")
    add("--resume", metavar="DIR", help="continue the interrupted run saved in DIR")
    add("--validate", action="store_true", help="also hold-test the grasp in MuJoCo (needs mujoco)")
    add("--no-plots", action="store_true", help="skip the PNG pictures")
    bar = p.add_mutually_exclusive_group()
    bar.add_argument("--progress", action="store_true", default=None,
                     help="show a progress bar (default: when stderr is a terminal)")
    bar.add_argument("--no-progress", dest="progress", action="store_false")
    add("--compile-threads", type=int, metavar="N", default=3 if (os.cpu_count() or 1) > 2 else 2,
        help="threads compiling the programs ahead (default 3, 2 on <= 2 cores; 0: none)")
    cache = p.add_mutually_exclusive_group()
    cache.add_argument("--cache-dir", metavar="DIR",
                       help="persistent XLA compilation cache (default $JAXGRASP_CACHE_DIR, else "
                       "~/.cache/jaxgrasp/xla; a repeated run then skips most compilation)")
    cache.add_argument("--no-cache", action="store_true", help="compile afresh, write no cache")
    return p


def config_from_args(args) -> RunConfig:
    from jaxgrasp import fitness

    toml = config.load_toml(args.config) if args.config else {}
    weights = dict(toml.pop("weights", None) or {})
    for item in args.weights or ():
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--weights expects NAME=VALUE, got {item!r}")
        try:
            weights[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--weights {name}: {value!r} is not a number") from None
    triple = lambda v: tuple(v) if v else None
    flags = dict(preset=args.preset, hand=args.hand, objective=args.objective,
                 fingertips=triple(args.fingertips), object=args.object, radius=args.radius,
                 height=args.height, mesh=args.mesh, scale=args.scale,
                 size=triple(args.size), position=triple(args.position),
                 euler=triple(args.euler), sphere_radius=args.sphere_radius,
                 max_penetration=args.max_penetration, weights=weights or None,
                 wrist=args.wrist,
                 search=dict(population=args.population, generations=args.generations,
                             seed=args.seed, chunk=args.chunk, restarts=args.restarts,
                             pick=args.pick, candidates=args.candidates,
                             candidate_distance=args.candidate_distance,
                             squeeze=args.squeeze))
    return config.resolve(toml=toml, flags=flags, valid_weights=set(fitness.TERMS))


class _StopOnInterrupt:
    """The first Ctrl-C (SIGINT) stops the search loop after the chunk in progress (an
    interrupt at any point could leave a runtime lock held); a second one stops at once."""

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


def search_loop(cfg: RunConfig, search, *, state=None, history=None, archive=None,
                progress=False, checkpoint_dir=None, wall_before=0.0, executor=None):
    """Run the search in chunks (:func:`jaxgrasp.search.run_chunks`) with a progress bar,
    checkpoints and Ctrl-C; the history holds a value per generation (``restarts`` K > 1: a
    row of K); with ``cfg.candidates`` the population is merged into the archive of distinct
    grasps every :data:`~jaxgrasp.search.ARCHIVE_EVERY` generations
    (:func:`jaxgrasp.search.run_chunks_archived`), whatever ``cfg.chunk``; checkpoints and
    progress come every ``cfg.chunk``. Returns ``(state, history dict, wall seconds,
    interrupted, archive)``; ``state`` is None if a second Ctrl-C interrupted the
    initialisation."""
    import jax
    import numpy as np

    from jaxgrasp.search import best_restart, run_chunks_archived

    history = history or {"best": [], "mean": [], "feasible_fraction": []}
    t0 = time.perf_counter()
    interrupted, stop = False, _StopOnInterrupt()
    try:
        for state, chunk, archive in run_chunks_archived(  # noqa: B020
                search, jax.random.key(cfg.seed), cfg.chunk, cfg.candidates,
                cfg.candidate_distance, restarts=cfg.restarts, state=state, archive=archive,
                executor=executor):
            done = int(np.max(state.generation))
            if chunk is not None:
                for k in history:  # [n], or [K, n] for restarts: stored per generation
                    history[k].extend(np.asarray(getattr(chunk, k)).T.tolist())
            if chunk is not None and (done % cfg.chunk == 0 or done == cfg.generations):
                if checkpoint_dir:
                    save_checkpoint(checkpoint_dir, cfg, state, history,
                                    wall_before + time.perf_counter() - t0, archive)
                if progress:
                    best = float(state.best_fitness[() if cfg.restarts == 1 else
                                                    best_restart(search, state)])
                    bar = "#" * (30 * done // max(cfg.generations, 1))
                    print(f"\r[{bar:.<30}] {done}/{cfg.generations} generations  best {best:.4f}"
                          f"  {time.perf_counter() - t0:.1f} s", end="", file=sys.stderr,
                          flush=True)
            if stop.requested:  # a first Ctrl-C before the first chunk: generation 0 saved
                break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stop.restore()
    if progress:
        sys.stderr.write("\n")
    return (state, history, wall_before + time.perf_counter() - t0,
            interrupted or stop.requested, archive)


def main(argv=None) -> int:
    try:
        return _main(parser().parse_args(argv))
    except ConfigError as e:
        print(f"jaxgrasp.run: error: {e}", file=sys.stderr)
        return 2


def _main(args) -> int:
    if args.resume:
        cfg, state, history, wall = load_checkpoint(args.resume)
        archive = load_archive(args.resume)
    else:
        cfg, state, history, wall = config_from_args(args), None, None, 0.0
        archive = None
    out = args.out or args.resume
    if args.compile_threads < 0:
        raise ConfigError(f"compile-threads must be >= 0, got {args.compile_threads}")
    config.use_compilation_cache(None if args.no_cache else
                                 args.cache_dir or config.default_cache_dir())
    problem, box, search = config.build(cfg)
    # The programs compile side by side, the longest (the report's) first: it then compiles
    # beside the search's programs and their run
    with (concurrent.futures.ThreadPoolExecutor(args.compile_threads, "jaxgrasp-jit")
          if args.compile_threads else contextlib.nullcontext()) as pool:
        if pool is not None:
            pool.submit(problem.compile_report)
        state, history, wall, interrupted, archive = search_loop(
            cfg, search, state=state, history=history, archive=archive, checkpoint_dir=out,
            wall_before=wall,
            progress=sys.stderr.isatty() if args.progress is None else args.progress,
            executor=pool)
        if interrupted and state is None:
            print("jaxgrasp.run: interrupted during the initialisation; nothing to save",
                  file=sys.stderr)
            return 130
        if interrupted:
            save_checkpoint(out or INTERRUPT_DIR, cfg, state, history, wall, archive)
            print(f"jaxgrasp.run: interrupted at generation {int(state.generation.max())}; "
                  f"checkpoint in {out or INTERRUPT_DIR}/. Resume with: python -m jaxgrasp.run "
                  f"--resume {out or INTERRUPT_DIR}", file=sys.stderr)
            return 130
        import numpy as np

        from jaxgrasp.search import best_restart, candidate_grasps, physics_pick, restart_state
        from jaxgrasp.validate import validate_result

        restarts, held, candidates = None, None, None
        try:  # the hold test needs mujoco
            if cfg.candidates:  # from the archive and every restart's final population
                candidates = candidate_grasps(search, state, cfg.candidates,
                                              cfg.candidate_distance, archive=archive,
                                              config=cfg.hold_test())
            if cfg.restarts > 1:  # report, plot and write the winning restart
                restarts, w = state, best_restart(search, state)
                if cfg.pick == "physics":
                    w, held = physics_pick(problem.hand, box, search, state,
                                           config=cfg.hold_test())
                state = restart_state(state, w)
                history = {k: np.asarray(v, float).reshape(-1, cfg.restarts)[:, w].tolist()
                           for k, v in history.items()}
            result = config.result_record(cfg, problem, search, state, history, wall,
                                          restarts=restarts, held=held, candidates=candidates)
            if args.validate:
                result["validation"] = validate_result(result, cfg.hold_test())
        except ModuleNotFoundError as e:
            if e.name != "mujoco":
                raise
            raise ConfigError("the MuJoCo hold test (--pick physics, --candidates, --validate) "
                              "needs mujoco: pip install 'jaxgrasp[physics]'") from None
        print(summary(result))
        if out:
            best = (candidates[result["best_candidate"]]["genome"] if candidates
                    else search.genome(state.best_genome))
            written = write_outputs(out, result, history, problem, best,
                                    plots=not args.no_plots, candidates=candidates)
            print(f"  wrote {', '.join(f'{out}/{name}' for name in written)}")
        return 0


if __name__ == "__main__":
    sys.exit(main())
