"""Compile time of the programs a grasp search compiles, side by side in one process.

    python -m benchmarks.compile_time [--generations 200] [--programs fitness,run] [--cli R]
        [--json FILE]

The default problem of ``python -m jaxgrasp.run`` (Salisbury hand, long box, every default
term and rule). For each program: tracing and lowering (Python/JAX) and XLA's compile, in
seconds; the persistent compilation cache is not used. The programs:

* ``fitness``: the population's fitness alone (``vmap`` over 796 genomes, the box an argument
  as in the search) — one copy of the fitness, the unit the others are measured in;
* ``run``: a whole search (``search.run``: initialisation and generation loop);
* ``run_resumed``: the generation loop alone (``search.run(..., state=...)``);
* ``evaluate``: every term and rule of one grasp (``problem.evaluate``);
* ``grasp_quality``: the literature metrics of one grasp (``problem.quality``);
* ``report``: both, as the CLI compiles them (one program, ``problem.compile_report()``; its
  XLA time is JAX's ``backend_compile_duration`` event, the rest is tracing and lowering).

``--cli R``: also the whole default job, ``python -m jaxgrasp.run --no-cache`` (nothing written), as
separate processes, R times each way, alternating: its programs compiled one after another
as they are needed (``--compile-threads 0``) and side by side in threads, the report's
beside the search's and their run (the default); seconds of the process, the printed search
wall time, and the fitness (the same in both).

``run / fitness`` and ``run / run_resumed`` are the ratios to read: the initialisation runs in
the generation loop and shares its compiled fitness, so ``run / run_resumed`` is near 1.

Results: ``benchmarks/results/compile-time_<device>.json`` (``--json`` elsewhere), overwritten
by the next run.
"""

from __future__ import annotations

import argparse
import time

from benchmarks import common

PROGRAMS = ("fitness", "run", "run_resumed", "evaluate", "grasp_quality", "report")


def _timed(fn, *args) -> dict:
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    return {"trace_lower_s": t1 - t0, "xla_s": t2 - t1, "total_s": t2 - t0}


def _timed_compile(compile_fn) -> dict:
    """:func:`_timed` of ``compile_fn()``, which traces, lowers and compiles in one call: the
    XLA part read from JAX's monitoring events."""
    import jax.monitoring

    xla = []

    def listen(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            xla.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        t0 = time.perf_counter()
        compile_fn()
        total = time.perf_counter() - t0
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return {"trace_lower_s": total - sum(xla), "xla_s": sum(xla), "total_s": total}


def measure(generations: int, programs=PROGRAMS) -> dict:
    """``{program: {trace_lower_s, xla_s, total_s, per_fitness}}`` for ``programs`` (the
    fitness always: it is the unit of ``per_fitness``)."""
    import jax
    import jax.numpy as jnp

    cfg = common.grasp_config(search=dict(generations=generations))
    _, problem, box, search = common.grasp_setup(cfg)
    key = jax.random.key(0)
    q = jnp.zeros(problem.genome_shape)
    population = jnp.zeros((search.num_offspring, *problem.genome_shape))
    state = jax.eval_shape(lambda: search.init(key, box)) if "run_resumed" in programs else None
    jobs = {
        "fitness": lambda: _timed(jax.jit(jax.vmap(problem.fitness, in_axes=(0, None))),
                                  population, box),
        "run": lambda: _timed(jax.jit(lambda k, b: search.run(k, generations, b)), key, box),
        "run_resumed": lambda: _timed(jax.jit(lambda k, s, b: search.run(k, generations, b,
                                                                     state=s)), key, state, box),
        "evaluate": lambda: _timed(jax.jit(problem.evaluate), q, box),
        "grasp_quality": lambda: _timed(jax.jit(problem.quality), q, box),
        "report": lambda: _timed_compile(problem.compile_report),
    }
    out = {name: job() for name, job in jobs.items() if name == "fitness" or name in programs}
    unit = out["fitness"]["total_s"]
    for row in out.values():
        row["per_fitness"] = row["total_s"] / unit
    return out


def cli_wall(repeats: int) -> dict:
    """The default job's process wall time, programs compiled one by one vs side by side."""
    import re
    import subprocess
    import sys

    ways = {"one_by_one": ["--compile-threads", "0"], "side_by_side": []}
    rows = {name: {"process_s": [], "search_wall_s": [], "fitness": []} for name in ways}
    for _ in range(repeats):
        for name, extra in ways.items():
            t0 = time.perf_counter()
            done = subprocess.run([sys.executable, "-m", "jaxgrasp.run", "--no-cache",
                                   "--no-progress", *extra],
                                  capture_output=True, text=True, check=True)
            rows[name]["process_s"].append(time.perf_counter() - t0)
            text = done.stdout
            rows[name]["search_wall_s"].append(float(re.search(r"wall time ([\d.]+) s", text)[1]))
            rows[name]["fitness"].append(float(re.search(r"fitness\s+([-\d.]+)", text)[1]))
    return rows


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m benchmarks.compile_time",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--generations", type=int, default=200, help="scan length of the runs")
    p.add_argument("--programs", default=",".join(PROGRAMS),
                   help=f"comma-separated subset of {','.join(PROGRAMS)} (default all)")
    p.add_argument("--cli", type=int, default=0, metavar="R",
                   help="also time the default CLI job R times each way (see above)")
    p.add_argument("--json", metavar="FILE",
                   help="default: benchmarks/results/compile-time_<device>.json")
    args = p.parse_args(argv)
    programs = [s.strip() for s in args.programs.split(",") if s.strip()]
    bad = sorted(set(programs) - set(PROGRAMS))
    if bad:
        p.error(f"unknown programs {bad}")
    import jax

    cached = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)  # time every compile
    try:
        cases = measure(args.generations, programs)
    finally:
        jax.config.update("jax_enable_compilation_cache", cached)
    print(f"{'program':16s} {'trace+lower':>12s} {'XLA':>8s} {'total':>8s} {'/ fitness':>10s}")
    for name, row in cases.items():
        print(f"{name:16s} {row['trace_lower_s']:10.2f} s {row['xla_s']:6.2f} s "
              f"{row['total_s']:6.2f} s {row['per_fitness']:9.2f}x")
    result = {"cases": cases, "generations": args.generations}
    if "run" in cases and "run_resumed" in cases:
        ratio = cases["run"]["total_s"] / cases["run_resumed"]["total_s"]
        result["run_over_resumed"] = ratio
        print(f"run / run_resumed: {ratio:.2f}")
    if args.cli:
        result["cli"] = rows = cli_wall(args.cli)
        print(f"\n{'default job, programs':22s} {'process (each run)':>28s} "
              f"{'search wall':>22s}  fitness")
        for name, row in rows.items():
            print(f"{name.replace('_', ' '):22s} "
                  f"{' / '.join(f'{t:.1f}' for t in row['process_s']):>26s} s "
                  f"{' / '.join(f'{t:.1f}' for t in row['search_wall_s']):>20s} s  "
                  f"{sorted(set(row['fitness']))}")
        a, b = (min(rows[n]["process_s"]) for n in ("one_by_one", "side_by_side"))
        result["cli_best_ratio"] = a / b
        print(f"best process time, one by one / side by side: {a / b:.2f}")
    return common.finish(result, args.json or common.result_path("compile-time"))


if __name__ == "__main__":
    main()
