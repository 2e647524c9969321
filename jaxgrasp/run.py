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
import json
import os
import signal
import sys
import threading
import time

from jaxgrasp import config
from jaxgrasp.config import PRESETS, ConfigError, RunConfig
from jaxgrasp.objectives import OBJECTIVES

INTERRUPT_DIR = "jaxgrasp-interrupted"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not usage + traceback
        raise ConfigError(message)


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m jaxgrasp.run",
                description="Evolve a grasp of a box for a multi-fingered hand (inches, degrees).")
    add = p.add_argument
    add("--preset", help=f"{', '.join(PRESETS)} (default long-vertical, the paper's Example 1)")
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
    add("--pick", metavar="fitness|physics", help="the restart reported: the best (default) or "
        "the best that holds in the MuJoCo hold test (needs --restarts K > 1 and mujoco)")
    add("--objective", help=f"base weights: {', '.join(OBJECTIVES)} (default paper)")
    add("--weights", nargs="+", metavar="NAME=VALUE", help="override single weights")
    add("--sphere-radius", type=float, help="virtual-sphere radius, in (default 0.375)")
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
                 size=triple(args.size), position=triple(args.position),
                 euler=triple(args.euler), sphere_radius=args.sphere_radius,
                 max_penetration=args.max_penetration, weights=weights or None,
                 search=dict(population=args.population, generations=args.generations,
                             seed=args.seed, chunk=args.chunk, restarts=args.restarts,
                             pick=args.pick))
    return config.resolve(toml=toml, flags=flags, valid_weights=set(fitness.TERMS))


def _atomic_write(path: str, text: str):
    with open(path + ".tmp", "w", newline="") as f:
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


def search_loop(cfg: RunConfig, search, *, state=None, history=None, progress=False,
                checkpoint_dir=None, wall_before=0.0, executor=None):
    """Run the search in chunks (:func:`jaxgrasp.search.run_chunks`) with a progress bar,
    checkpoints and Ctrl-C; the history holds a value per generation (``restarts`` K > 1: a
    row of K). Returns ``(state, history dict, wall seconds, interrupted)``; ``state`` is
    None if a second Ctrl-C interrupted the initialisation."""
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
                    best = float(state.best_fitness[() if cfg.restarts == 1 else
                                                    best_restart(search, state)])
                    done = int(np.max(state.generation))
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
    return state, history, wall_before + time.perf_counter() - t0, interrupted or stop.requested


def _weighted(result: dict) -> dict:  # the terms that carry weight: summary and picture
    return {k: v for k, v in result["components"].items() if result["weights"].get(k)}


def summary(result: dict) -> str:
    """The printed summary: the fitness, the terms that carry weight, the quality block."""
    lines = [f"jaxgrasp {result['jaxgrasp_version']}: {result['preset']} "
             f"(box {' x '.join(f'{v:g}' for v in result['object']['size'])} in), "
             f"population {result['population']}, {result['generations']} generations, "
             f"seed {result['seed']}",
             f"  fitness   {result['fitness']:.4f}   feasible: {result['feasible']}"]
    weighted = _weighted(result)
    width = max([16] + [len(name) for name in weighted])
    for name, value in weighted.items():
        lines.append(f"  {name:<{width}} {value:10.4f}   x weight {result['weights'][name]:g}")
    qual = result.get("quality")
    if qual:
        lines.append(f"  quality: Q1 {qual['epsilon']:.4f}, force closure "
                     f"{'yes' if qual['force_closure'] else 'no'}, "
                     f"{qual['fingers_touching']:g} fingertips touching")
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
    rows = zip(history["best"], history["mean"], history["feasible_fraction"])
    lines = ["generation,best,mean,feasible_fraction"] + [
        f"{i},{','.join(f'{v:.7g}' for v in row)}" for i, row in enumerate(rows, 1)]
    _atomic_write(os.path.join(directory, "history.csv"),  # the csv module's line ends
                  "".join(line + "\r\n" for line in lines))
    if plots:
        from jaxgrasp import viz

        title = (f"{result['preset']}: fitness {result['fitness']:.3f}"
                 f"{'' if result['feasible'] else ' (INFEASIBLE)'}")
        viz.plot_grasp(problem.hand, q, problem.obj, result["sphere_radius"], title=title,
                       components=_weighted(result),
                       path=os.path.join(directory, "grasp.png"))
        viz.plot_convergence(history, path=os.path.join(directory, "convergence.png"))


def main(argv=None) -> int:
    try:
        return _main(parser().parse_args(argv))
    except ConfigError as e:
        print(f"jaxgrasp.run: error: {e}", file=sys.stderr)
        return 2


def _main(args) -> int:
    if args.resume:
        cfg, state, history, wall = load_checkpoint(args.resume)
    else:
        cfg, state, history, wall = config_from_args(args), None, None, 0.0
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
        state, history, wall, interrupted = search_loop(
            cfg, search, state=state, history=history, checkpoint_dir=out, wall_before=wall,
            progress=sys.stderr.isatty() if args.progress is None else args.progress,
            executor=pool)
        if interrupted and state is None:
            print("jaxgrasp.run: interrupted during the initialisation; nothing to save",
                  file=sys.stderr)
            return 130
        if interrupted:
            save_checkpoint(out or INTERRUPT_DIR, cfg, state, history, wall)
            print(f"jaxgrasp.run: interrupted at generation {int(state.generation.max())}; "
                  f"checkpoint in {out or INTERRUPT_DIR}/. Resume with: python -m jaxgrasp.run "
                  f"--resume {out or INTERRUPT_DIR}", file=sys.stderr)
            return 130
        import numpy as np

        from jaxgrasp.search import best_restart, physics_pick, restart_state
        from jaxgrasp.validate import validate_result

        restarts, held = None, None
        try:  # the hold test needs mujoco
            if cfg.restarts > 1:  # report, plot and write the winning restart
                restarts, w = state, best_restart(search, state)
                if cfg.pick == "physics":
                    w, held = physics_pick(problem.hand, box, search, state)
                state = restart_state(state, w)
                history = {k: np.asarray(v, float).reshape(-1, cfg.restarts)[:, w].tolist()
                           for k, v in history.items()}
            result = config.result_record(cfg, problem, search, state, history, wall,
                                          restarts=restarts, held=held)
            if args.validate:
                result["validation"] = validate_result(result)
        except ModuleNotFoundError as e:
            if e.name != "mujoco":
                raise
            raise ConfigError("the MuJoCo hold test (--pick physics, --validate) needs mujoco: "
                              "pip install 'jaxgrasp[physics]'") from None
        print(summary(result))
        if out:
            write_outputs(out, result, history, problem, search.genome(state.best_genome),
                          plots=not args.no_plots)
            print(f"  wrote {out}/result.json, history.csv"
                  f"{'' if args.no_plots else ', grasp.png, convergence.png'}")
        return 0


if __name__ == "__main__":
    sys.exit(main())
