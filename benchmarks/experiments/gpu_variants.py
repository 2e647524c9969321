"""Engine and fitness variants side by side on one device, and where a generation's time goes.

    python -m benchmarks.experiments.gpu_variants --variants base nostore [--json out.json]
    python -m benchmarks.experiments.gpu_variants --profile [--batch 128] [--json prof.json]

An untested investigation (see README.md here): the variants patch private internals of
jaxgrasp, so a change of those internals may break it. Made for a GPU; it runs anywhere.

Variants: each runs in its own Python process, because it patches jaxgrasp before the first
trace. Each times the paper run (default config: 400 x 5000, best of 3 after a compile run)
and one vmapped batch of ``--batch`` searches of ``--batch-generations`` generations (best of
2 after a compile run; ``benchmarks.common.time_repeats``), and prints one table row and JSON:

* ``base``: the code as it is.
* ``unroll=N``: ``SearchConfig.unroll = N`` (generations per iteration of the compiled loop).
* ``cmdbuf``: XLA command buffers (CUDA graphs) for while loops and conditionals.
* ``unred``: every ``jnp.sum/all/any/max/min`` of at most 64 elements per genome in the fitness
  (``fitness``, ``geometry``, ``terms``, ``rules``, ``objects``) and kinematics written as a
  chain of elementwise operations (no reduction kernels).
* ``nostore``: ``tracing.store_once`` as the identity: the joint sines and cosines and the
  box-frame fingertip centres and directions are recomputed inside the kernels that read
  them instead of stored first.
* ``nobarrier``: ``tracing.barrier``, the optimization barrier of the sphere area's
  per-finger operands (stored once for XLA:CPU), as the identity.
* ``refill-scatter`` / ``refill-search``: the compaction of infeasible slots
  (``evolve._compaction``) by that form (``evolve._refill_by_*``) on every platform: a
  cumulative sum and a scatter (the CPU's form) or a cumulative sum and its binary search (the
  GPU's form).

``a+b`` combines variants. ``--chunk C`` runs the batch in chunks of ``C`` searches;
``--generations 0`` skips the paper run.

``--profile``: one process, the default code (or one ``--variants`` entry): the device
kernels of 200 generations of the paper run and of 50 generations of one vmapped batch, from
a ``jax.profiler`` trace (perfetto JSON, kernel times from CUPTI), as calls and microseconds
per generation, largest first. On a CPU the trace holds no device kernels.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import subprocess
import sys
import tempfile
import time

VARIANTS = ("base", "unroll=N", "cmdbuf", "unred", "nostore", "nobarrier", "refill-scatter",
            "refill-search")
CMDBUF_FLAGS = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"


class _UnrolledReductions:
    """``jax.numpy`` whose small reductions (<= 64 elements per genome) are elementwise chains."""

    def __init__(self, jnp):
        self._jnp = jnp

    def __getattr__(self, name):
        return getattr(self._jnp, name)

    def _reduce(self, op, name, x, axis=None, keepdims=False, **kw):
        jnp = self._jnp
        x = jnp.asarray(x)
        if kw or x.ndim == 0 or x.size > 64 or not (axis is None or isinstance(axis, int)):
            return getattr(jnp, name)(x, axis=axis, keepdims=keepdims, **kw)
        if name in ("all", "any"):
            x = x.astype(bool)
        ax = 0 if axis is None else axis % x.ndim
        y = jnp.moveaxis(x.reshape(-1) if axis is None else x, ax, 0)
        acc = y[0]
        for k in range(1, y.shape[0]):
            acc = op(acc, y[k])
        if keepdims:
            acc = jnp.reshape(acc, (1,) * x.ndim) if axis is None else jnp.expand_dims(acc, ax)
        return acc

    def sum(self, x, axis=None, **kw):
        return self._reduce(self._jnp.add, "sum", x, axis, **kw)

    def all(self, x, axis=None, **kw):
        return self._reduce(self._jnp.logical_and, "all", x, axis, **kw)

    def any(self, x, axis=None, **kw):
        return self._reduce(self._jnp.logical_or, "any", x, axis, **kw)

    def max(self, x, axis=None, **kw):
        return self._reduce(self._jnp.maximum, "max", x, axis, **kw)

    def min(self, x, axis=None, **kw):
        return self._reduce(self._jnp.minimum, "min", x, axis, **kw)


def _apply(variant: str) -> int:
    """Patch jaxgrasp for ``variant`` (before anything is traced); returns the scan unroll.

    ``a+b`` applies ``a`` and ``b``."""
    import jax.numpy as jnp

    from jaxgrasp import evolve, fitness, geometry, kinematics, objects, rules, terms, tracing

    if "+" in variant:
        return max(_apply(v) for v in variant.split("+"))
    if variant.startswith("unroll="):
        return int(variant.split("=", 1)[1])
    if variant == "unred":
        for module in (fitness, geometry, terms, rules, objects, kinematics):
            module.jnp = _UnrolledReductions(jnp)
    elif variant == "nostore":
        tracing.store_once = lambda values, ref: tuple(values)
    elif variant == "nobarrier":
        tracing.barrier = lambda x: x
    elif variant.startswith("refill-"):
        form = getattr(evolve, "_refill_by_" + variant.split("-", 1)[1], None)
        if form is None:
            raise SystemExit(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
        evolve._compaction = form
    elif variant not in ("base", "cmdbuf"):
        raise SystemExit(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
    return 1


def _child(variant: str, generations: int, batch: int, batch_generations: int,
           chunk: int | None = None) -> dict:
    unroll = _apply(variant)
    import dataclasses

    import jax

    from benchmarks.common import grasp_config, grasp_setup, time_repeats
    from jaxgrasp import evolve

    # the mutation schedule spans the paper run (the batch runs its first generations)
    _, _, box, search = grasp_setup(grasp_config(search=dict(generations=generations or 5000)))
    if unroll > 1:  # a plain GeneticSearch of the same fitness and (annealed) settings
        search = evolve.GeneticSearch(search.fitness, search.lower, search.upper,
                                      **{**dataclasses.asdict(search.config), "unroll": unroll})
    row = dict(variant=variant, device=str(jax.devices()[0].device_kind), jax=jax.__version__)
    if generations:
        paper = time_repeats(lambda: jax.block_until_ready(
            search.run(jax.random.key(1), generations, box).best_fitness), 3, budget_s=1e9)
        best_s = min(paper["times"])
        row.update(paper_compile_s=paper["first_s"], paper_s=best_s,
                   paper_us_per_gen=best_s / generations * 1e6,
                   paper_best=float(paper["result"]))
    if batch:
        keys = jax.random.split(jax.random.key(3), batch)
        runs = time_repeats(lambda: jax.block_until_ready(evolve.run_batch(
            search, keys, box, in_axes=None, chunk_size=chunk,
            num_generations=batch_generations).best_fitness), 2, budget_s=1e9)
        best_s = min(runs["times"])
        evals = batch * search.num_offspring * batch_generations
        row.update(batch=batch, chunk=chunk, batch_generations=batch_generations,
                   batch_compile_s=runs["first_s"], batch_s=best_s,
                   batch_us_per_gen=best_s / batch_generations * 1e6,
                   batch_evals_per_s=evals / best_s)
    return row


def kernel_table(trace_dir: str, generations: int) -> dict:
    """Device kernels of the perfetto trace under ``trace_dir``: calls and us per generation."""
    files = glob.glob(os.path.join(trace_dir, "**", "*perfetto_trace.json.gz"), recursive=True)
    if not files:
        return {"error": "no perfetto trace written"}
    with gzip.open(files[0]) as f:
        events = json.load(f)
    events = events["traceEvents"] if isinstance(events, dict) else events
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    device = {pid for pid, name in names.items() if "gpu" in name.lower()
              or "device" in name.lower()}
    agg = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        if e.get("ph") == "X" and e.get("pid") in device:
            a = agg[e["name"]]
            a[0] += 1
            a[1] += float(e.get("dur", 0.0))
    rows = sorted(([n, c / generations, t / generations] for n, (c, t) in agg.items()),
                  key=lambda r: -r[2])
    return {"kernels_per_gen": sum(r[1] for r in rows),
            "device_us_per_gen": sum(r[2] for r in rows),
            "rows": [dict(kernel=n, calls_per_gen=c, us_per_gen=t) for n, c, t in rows]}


def profile(batch: int, variant: str = "base", chunk: int | None = None) -> dict:
    _apply(variant)
    import jax

    from benchmarks.common import grasp_config, grasp_setup
    from jaxgrasp import evolve

    _, _, box, search = grasp_setup(grasp_config(search=dict(generations=200)))
    cases = {"paper": (200, lambda g: search.run(jax.random.key(1), g, box).best_fitness)}
    if batch:
        keys = jax.random.split(jax.random.key(3), batch)
        cases[f"batch{batch}"] = (50, lambda g: evolve.run_batch(
            search, keys, box, in_axes=None, num_generations=g, chunk_size=chunk).best_fitness)
    out = {}
    for name, (g, fn) in cases.items():
        jax.block_until_ready(fn(g))  # compile
        t0 = time.perf_counter()
        jax.block_until_ready(fn(g))
        wall = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d, create_perfetto_trace=True):
                jax.block_until_ready(fn(g))
            table = kernel_table(d, g)
        out[name] = dict(generations=g, wall_us_per_gen=wall / g * 1e6, **table)
        print(f"{name}: {g} generations, wall {wall / g * 1e6:.1f} us/gen, "
              f"{table.get('kernels_per_gen', 0):.1f} kernels and "
              f"{table.get('device_us_per_gen', 0):.1f} us of device time per generation")
        for r in table.get("rows", [])[:30]:
            print(f"  {r['calls_per_gen']:6.2f}/gen {r['us_per_gen']:9.2f} us/gen  "
                  f"{r['kernel'][:90]}")
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m benchmarks.experiments.gpu_variants",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", nargs="+", default=["base"],
                   help=f"from: {', '.join(VARIANTS)} (default base)")
    p.add_argument("--profile", action="store_true", help="per-kernel profile instead")
    p.add_argument("--generations", type=int, default=5000)
    p.add_argument("--batch", type=int, default=128, help="searches in the batch case (0: none)")
    p.add_argument("--batch-generations", type=int, default=500)
    p.add_argument("--chunk", type=int, default=None,
                   help="run_batch's chunk_size in the batch case (default: one vmap)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per variant process")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(_child(args.child, args.generations, args.batch,
                                args.batch_generations, args.chunk)))
        return {}
    if args.profile:
        if len(args.variants) != 1:
            raise SystemExit("--profile takes one variant (a+b combines)")
        result = {"profile": profile(args.batch, args.variants[0], args.chunk)}
    else:
        rows = []
        for variant in args.variants:
            env = dict(os.environ)
            if variant == "cmdbuf":
                env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + CMDBUF_FLAGS).strip()
            cmd = [sys.executable, "-m", "benchmarks.experiments.gpu_variants", "--child", variant,
                   "--generations", str(args.generations), "--batch", str(args.batch),
                   "--batch-generations", str(args.batch_generations)]
            if args.chunk:
                cmd += ["--chunk", str(args.chunk)]
            try:
                done = subprocess.run(cmd, env=env, capture_output=True, text=True,
                                      timeout=args.timeout)
                lines = [s for s in done.stdout.splitlines() if s.startswith("{")]
                row = json.loads(lines[-1]) if lines else {
                    "variant": variant, "error": done.stderr.strip().splitlines()[-1:]}
            except subprocess.TimeoutExpired:
                row = {"variant": variant, "error": f"over {args.timeout:.0f} s"}
            rows.append(row)
            if "error" in row:
                print(f"{variant:16s} failed: {row['error']}", flush=True)
            else:
                print(f"{variant:16s}"
                      + (f" paper {row['paper_s']:.3f} s ({row['paper_us_per_gen']:.1f} us/gen,"
                         f" compile {row['paper_compile_s']:.1f} s, best {row['paper_best']:.4f})"
                         if "paper_s" in row else "")
                      + (f"; batch {row['batch']}: {row['batch_us_per_gen']:.1f} us/gen, "
                         f"{row['batch_evals_per_s']:.3g} evals/s" if "batch_s" in row
                         else ""), flush=True)
        result = {"variants": rows}
    from benchmarks.common import finish

    return finish(result, args.json)


if __name__ == "__main__":
    main()
