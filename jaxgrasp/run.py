"""``python -m jaxgrasp.run``: evolve a grasp of a box, print a summary, write the results.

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
import csv
import json
import os
import signal
import sys
import threading
import time

from jaxgrasp.config import PRESETS, ConfigError, RunConfig, build, load_toml, resolve
from jaxgrasp.objectives import OBJECTIVES

INTERRUPT_DIR = "jaxgrasp-interrupted"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not usage + traceback
        raise ConfigError(message)


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m jaxgrasp.run",
                description="Evolve a grasp of a box for a multi-fingered hand (inches, degrees).")
    add = p.add_argument
    add("--preset", help=f"one of: {', '.join(PRESETS)} (default long-vertical, the paper's "
        "Example 1)")
    add("--config", metavar="FILE", help="TOML settings file; flags override it")
    add("--hand", help="hand name (default salisbury)")
    add("--size", nargs=3, type=float, metavar=("LX", "LY", "LZ"), help="box side lengths, in")
    add("--position", nargs=3, type=float, metavar=("X", "Y", "Z"),
        help="box centre in the hand frame, in")
    add("--euler", nargs=3, type=float, metavar=("RX", "RY", "RZ"),
        help="box orientation, XYZ Euler angles in degrees")
    add("--population", type=int, help="population size (default 400)")
    add("--generations", type=int, help="generations (default 5000)")
    add("--seed", type=int, help="random seed (default 0)")
    add("--restarts", type=int, metavar="K",
        help="independent searches, run together; the best is reported (default 1)")
    add("--pick", metavar="fitness|physics", help="which restart is reported: the best fitness "
        "(default) or the best that holds in the MuJoCo hold test (needs --restarts K > 1 and "
        "mujoco)")
    add("--objective", help=f"base weights: {', '.join(OBJECTIVES)} (default paper)")
    add("--weights", nargs="+", metavar="NAME=VALUE", help="override single weights")
    add("--sphere-radius", type=float, help="virtual-sphere radius, in (default 0.375)")
    add("--max-penetration", type=float,
        help="largest fingertip penetration into the object, in (default 0.05)")
    add("--chunk", type=int, help="generations per progress/checkpoint step (250)")
    add("--out", metavar="DIR", help="write result.json, history.csv, grasp.png, "
        "convergence.png and checkpoint.npz here")
    add("--resume", metavar="DIR", help="continue the interrupted run saved in DIR")
    add("--validate", action="store_true",
        help="also test the best grasp in MuJoCo physics (needs mujoco)")
    add("--no-plots", action="store_true", help="skip the PNG pictures")
    bar = p.add_mutually_exclusive_group()
    bar.add_argument("--progress", action="store_true", default=None,
                     help="show a progress bar (default: when stderr is a terminal)")
    bar.add_argument("--no-progress", dest="progress", action="store_false")
    add("--compile-threads", type=int, metavar="N", default=3 if (os.cpu_count() or 1) > 2 else 2,
        help="threads that compile the programs ahead, side by side (default 3: the report and "
        "the search's initialisation and loop at once; 2 on a machine of 2 cores or fewer; 0: "
        "each when first needed)")
    cache = p.add_mutually_exclusive_group()
    cache.add_argument("--cache-dir", metavar="DIR",
                       help="persistent XLA compilation cache (default $JAXGRASP_CACHE_DIR, else "
                       "~/.cache/jaxgrasp/xla; a repeated run then skips most compilation)")
    cache.add_argument("--no-cache", action="store_true",
                       help="compile everything afresh, write no cache")
    return p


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
    caches only programs that took at least a second to compile; nothing is deleted (JAX's
    size cap needs the ``filelock`` package). A directory that cannot be made leaves it off."""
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


def config_from_args(args) -> RunConfig:
    from jaxgrasp import fitness

    toml = load_toml(args.config) if args.config else {}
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
                 size=triple(args.size), position=triple(args.position),
                 euler=triple(args.euler), sphere_radius=args.sphere_radius,
                 max_penetration=args.max_penetration, weights=weights or None,
                 search=dict(population=args.population, generations=args.generations,
                             seed=args.seed, chunk=args.chunk, restarts=args.restarts,
                             pick=args.pick))
    return resolve(toml=toml, flags=flags, valid_weights=set(fitness.TERMS))


def _atomic_write(path: str, text: str):
    with open(path + ".tmp", "w") as f:
        f.write(text)
    os.replace(path + ".tmp", path)


def save_checkpoint(directory: str, cfg: RunConfig, state, history: dict, wall: float):
    import numpy as np

    from jaxgrasp.evolve import save_state

    os.makedirs(directory, exist_ok=True)
    save_state(os.path.join(directory, "checkpoint.npz"), state)
    tmp = os.path.join(directory, "history.npz.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in history.items()}, wall=wall)
    os.replace(tmp, os.path.join(directory, "history.npz"))
    _atomic_write(os.path.join(directory, "run_config.json"), json.dumps(cfg.to_dict(), indent=2))


def load_checkpoint(directory: str):
    """``(cfg, state, history, wall seconds)`` of a run saved by :func:`save_checkpoint`."""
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
    k = cfg.restarts
    if (state.population.ndim == 3) != (k > 1) or (k > 1 and state.population.shape[0] != k):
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


def search_loop(cfg: RunConfig, search, *, state=None, history=None, progress=False,
                checkpoint_dir=None, wall_before=0.0, executor=None):
    """Run the search in chunks (:func:`jaxgrasp.search.run_chunks`), with a progress bar,
    checkpoints and Ctrl-C. The history holds per generation a value, or for ``restarts``
    K > 1 a row of K values. Returns ``(state, history dict, wall seconds, interrupted)``;
    ``state`` is None if a second Ctrl-C interrupted the initialisation."""
    import jax
    import numpy as np

    from jaxgrasp.search import best_restart, run_chunks

    history = history or {"best": [], "mean": [], "feasible_fraction": []}
    t0 = time.perf_counter()
    interrupted, stop = False, _StopOnInterrupt()
    try:
        for state, chunk in run_chunks(search, jax.random.key(cfg.seed), cfg.chunk,  # noqa: B020
                                       restarts=cfg.restarts, state=state, executor=executor):
            if chunk is not None:
                for k in history:  # [n], or [K, n] for restarts: stored per generation
                    history[k].extend(np.asarray(getattr(chunk, k)).T.tolist())
                if checkpoint_dir:
                    save_checkpoint(checkpoint_dir, cfg, state, history,
                                    wall_before + time.perf_counter() - t0)
                if progress:
                    best = state.best_fitness[() if cfg.restarts == 1 else
                                              best_restart(search, state)]
                    done, bar = int(np.max(state.generation)), 30
                    filled = int(bar * done / max(cfg.generations, 1))
                    sys.stderr.write(f"\r[{'#' * filled}{'.' * (bar - filled)}] {done}/"
                                     f"{cfg.generations} generations  best {float(best):.4f}  "
                                     f"{time.perf_counter() - t0:.1f} s")
                    sys.stderr.flush()
            if stop.requested:  # a first Ctrl-C before the first chunk: generation 0 saved
                break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stop.restore()
    if progress:
        sys.stderr.write("\n")
    return state, history, wall_before + time.perf_counter() - t0, interrupted or stop.requested


def result_dict(cfg: RunConfig, problem, search, state, history, wall: float,
                restarts=None) -> dict:
    """The result.json dict of the best grasp in ``state`` (one search): ``problem.report``
    of it and the run's settings. ``restarts``: for ``restarts`` K > 1, the batched state of
    all K searches (``state`` and ``history`` are then the winner's); adds ``restarts``,
    ``best_restart`` and the per-restart best fitness, and counts every restart's
    evaluations."""
    import jax
    import numpy as np

    import jaxgrasp
    from jaxgrasp.search import best_restart

    r = problem.report(search.genome(state.best_genome))
    evaluations = int(state.evaluations if restarts is None else np.sum(restarts.evaluations))
    result = {
        "jaxgrasp_version": jaxgrasp.__version__, "jax_version": jax.__version__,
        "device": str(jax.devices()[0].device_kind), "preset": cfg.preset, "hand": cfg.hand,
        **{k: r[k] for k in ("joint_angles", "fingertips", "distal_directions")},
        "fingertip_radius": float(problem.hand.fingertip_radius),
        "sphere_radius": cfg.sphere_radius, "max_penetration": cfg.max_penetration,
        "object": {"type": "box", "size": list(cfg.size), "position": list(cfg.position),
                   "euler_deg": list(cfg.euler),
                   "rotation": np.asarray(cfg.rotation(), float).tolist()},
        **{k: r[k] for k in ("fitness", "components", "weights")},
        "feasible": r["feasible"] and bool(state.best_feasible),
        "rules": r["rules"], "quality": r["quality"],
        "population": cfg.search.population_size, "generations": int(state.generation),
        "seed": cfg.seed, "search": cfg.search_table(), "objective": cfg.objective,
        "evaluations": evaluations, "wall_time_s": wall,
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


def summary(result: dict) -> str:
    """The printed summary: the fitness, the terms that carry weight, the quality block."""
    lines = [f"jaxgrasp {result['jaxgrasp_version']}: {result['preset']} "
             f"(box {' x '.join(f'{v:g}' for v in result['object']['size'])} in), "
             f"population {result['population']}, {result['generations']} generations, "
             f"seed {result['seed']}",
             f"  fitness   {result['fitness']:.4f}   feasible: {result['feasible']}"]
    weighted = {k: v for k, v in result["components"].items() if result["weights"].get(k)}
    width = max([16] + [len(name) for name in weighted])
    for name, value in weighted.items():
        lines.append(f"  {name:<{width}} {value:10.4f}   x weight {result['weights'][name]:g}")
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
    eps = result["evaluations_per_s"]
    if eps:
        lines.append(f"  wall time {result['wall_time_s']:.2f} s (compilation included), "
                     f"{result['evaluations']} evaluations ({eps / 1e6:.2f} M/s)")
    if result.get("validation"):
        v = result["validation"]
        lines.append(f"  physics: {'HELD' if v['success'] else 'FAILED'} "
                     f"({sum(d['passed'] for d in v['directions'].values())}/6 directions, "
                     f"{v['fingers_in_contact']} fingers in contact, max penetration "
                     f"{v['max_penetration']:.3f} in = {25.4 * v['max_penetration']:.2f} mm)")
    return "\n".join(lines)


def write_outputs(directory: str, result: dict, history: dict, problem, q, plots: bool = True):
    """result.json, history.csv and (``plots``) grasp.png and convergence.png of genome ``q``."""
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

        title = (f"{result['preset']}: fitness {result['fitness']:.3f}"
                 f"{'' if result['feasible'] else ' (INFEASIBLE)'}")
        viz.plot_grasp(problem.hand, q, problem.obj, result["sphere_radius"], title=title,
                       components=result["components"],
                       path=os.path.join(directory, "grasp.png"))
        viz.plot_convergence(history, path=os.path.join(directory, "convergence.png"))


def _error(message: str) -> int:
    print(f"jaxgrasp.run: error: {message}", file=sys.stderr)
    return 2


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
        return _error(str(e))
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    threads = args.compile_threads
    # The programs compile side by side, the longest (the report's) first: it then compiles
    # beside the search's programs and their run
    with (concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix="jaxgrasp-jit")
          if threads else contextlib.nullcontext()) as pool:
        if pool is not None:
            pool.submit(problem.compile_report)
        state, history, wall, interrupted = search_loop(
            cfg, search, state=state, history=history, progress=progress,
            checkpoint_dir=out, wall_before=wall, executor=pool)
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
        import numpy as np

        from jaxgrasp.search import best_restart, physics_pick, restart_state

        restarts, held = None, None
        if cfg.restarts > 1:  # report, plot and write the winning restart
            restarts, w = state, best_restart(search, state)
            try:
                if cfg.pick == "physics":
                    w, held = physics_pick(problem.hand, box, search, state)
            except ModuleNotFoundError as e:
                return _error(f"--pick physics needs {e.name}: pip install 'jaxgrasp[physics]'")
            state = restart_state(state, w)
            history = {k: np.asarray(v, float).reshape(-1, cfg.restarts)[:, w].tolist()
                       for k, v in history.items()}
        result = result_dict(cfg, problem, search, state, history, wall, restarts=restarts)
        if held is not None:
            result.update(pick="physics", best_restart=w, restart_physics_success=held)
        if args.validate:
            from jaxgrasp.validate import validate_result

            try:
                result["validation"] = validate_result(result)
            except ModuleNotFoundError as e:
                return _error(f"--validate needs {e.name}: pip install 'jaxgrasp[physics]'")
        print(summary(result))
        if out:
            write_outputs(out, result, history, problem, search.genome(state.best_genome),
                          plots=not args.no_plots)
            print(f"  wrote {out}/result.json, history.csv"
                  f"{'' if args.no_plots else ', grasp.png, convergence.png'}")
        return 0


if __name__ == "__main__":
    sys.exit(main())
