"""What one generation of the GA engine costs: compiled ops per ``lax.scan`` iteration and time.

    python -m benchmarks.experiments.profile_engine [--baseline main] [--json out.json]

An untested investigation (see README.md here): it loads private parts of ``jaxgrasp.evolve``
(of the working tree and of a git revision), so a change of those may break it.

For the paper's settings (``jaxgrasp.config`` defaults: population 400, 2 elites, tournament 3,
subtree crossover, Gaussian mutation with an optax schedule, reflection; 796 evaluations per
generation) and two fitness functions -- a trivial one (a shifted sphere on a [3, 3] genome)
and the grasp fitness (``GraspProblem()`` on the long box of Example 1) -- this prints, per
engine:

* ``ops/gen``: the instructions of the compiled ``while`` body of ``GeneticSearch.run`` (the
  ``lax.scan`` over generations) that XLA executes as separate kernels (fusions, unfused
  reductions, gathers, copies, ...; parameters, tuples, constants and bitcasts excluded), nested
  loop bodies counted once. On a GPU each is (at least) one kernel launch, so this count is the
  latency proxy for a small population; ``fusions`` is the part of it that is ``fusion``.
  ``ops/gen, GPU path``: the same count with the engine's non-CPU code paths (``lax.
  platform_dependent`` branches for GPU/TPU, chosen by ``evolve._platform_forms``), compiled
  for the CPU: a proxy only, XLA:GPU fuses differently.
* ``flops/gen``, ``bytes/gen``: XLA's ``cost_analysis()`` of the compiled run; it counts a loop
  body once, whatever the trip count, so this is about one generation (plus the setup).
* ``wall us/gen``: wall time per generation, the minimum (and median) over ``--repeats`` timed
  runs of ``--generations`` generations from a given state (no init), engines timed in turn in
  one process so that load from other work hits both alike. ``CPU-time us/gen``: process CPU
  time (all threads) per generation, minimum over the repeats: less sensitive to other work
  than wall time, but XLA:CPU may run a large fused loop on two threads.

``--baseline REF`` also loads ``jaxgrasp/evolve.py`` as of git ``REF`` (default ``main``) and
measures it side by side with the working tree's engine. All numbers but ``us/gen`` are
deterministic for a given jax version.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import pathlib
import re
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]  # the repository
FREE = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast", "after-all",
        "opt-barrier"}


def load_engine(ref: str | None):
    """``jaxgrasp.evolve`` of the working tree (``ref=None``) or of git revision ``ref``."""
    if ref is None:
        from jaxgrasp import evolve
        return evolve
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{ref}:jaxgrasp/evolve.py"],
                         check=True, capture_output=True, text=True).stdout
    path = pathlib.Path(tempfile.mkdtemp()) / "evolve_baseline.py"
    path.write_text(src)
    name = "evolve_" + re.sub(r"\W", "_", ref)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _computations(hlo: str) -> dict[str, list[str]]:
    """Computation name -> its instruction lines, from ``compile().as_text()``."""
    comps, name = {}, None
    for line in hlo.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            name = m.group(1)
            comps[name] = []
        elif line.startswith("}"):
            name = None
        elif name is not None and "=" in line:
            comps[name].append(line.strip())
    return comps


def _opcode(line: str) -> str:
    m = re.match(r"^(?:ROOT )?%?[\w.\-]+ = .*?\s([a-z][\w\-]*)\(", line)
    return m.group(1) if m else "?"


def loop_ops(hlo: str, generations: int | None = None) -> dict:
    """Kernels per iteration of the outermost ``while`` loop (the scan over generations)."""
    comps = _computations(hlo)
    whiles = [x for n in comps for x in comps[n] if _opcode(x) == "while"]
    if generations is not None:  # the scan over generations: its trip count is known
        whiles = [x for x in whiles if f'"known_trip_count":{{"n":"{generations}"}}' in x] or whiles

    def count(name, seen):
        total, fusions, ops = 0, 0, {}
        for line in comps[name]:
            op = _opcode(line)
            if op in FREE:
                continue
            if op in ("while", "conditional", "call"):
                for sub in re.findall(r"(?:body|branch_computations|to_apply)=\{?%?([\w.\-]+)",
                                      line):
                    if sub in comps and sub not in seen:
                        t, f, o = count(sub, seen | {sub})
                        total, fusions = total + t, fusions + f
                        for k, v in o.items():
                            ops[k] = ops.get(k, 0) + v
                if op == "call":
                    continue
            total += 1
            fusions += op == "fusion"
            ops[op] = ops.get(op, 0) + 1
        return total, fusions, ops

    # among those, the loop with the largest body
    bodies = [re.search(r"body=%?([\w.\-]+)", x).group(1) for x in whiles]
    sizes = {b: count(b, {b}) for b in bodies}
    body = max(sizes, key=lambda b: sizes[b][0])
    total, fusions, ops = sizes[body]
    return {"ops": total, "fusions": fusions, "by_opcode": dict(sorted(ops.items()))}


def _gpu_path_ops(mod, search, fn, key, state, args):
    """Loop ops with the engine's non-CPU code paths (what a GPU runs), compiled for the CPU."""
    if not hasattr(mod, "_platform_forms"):
        return None
    with mod._platform_forms("default"):
        s = mod.GeneticSearch(search.fitness, search.lower, search.upper,
                              **{f.name: getattr(search.config, f.name)
                                 for f in dataclasses.fields(search.config)})
        g = jax.jit(lambda k, st, *a: s.run(k, 7, *a, state=st))
        return loop_ops(g.lower(key, state, *args).compile().as_text(), 7)["ops"]


def paper_config() -> dict:
    """The search settings of the CLI's default job, as GeneticSearch kwargs."""
    from benchmarks.common import grasp_setup

    *_, search = grasp_setup()
    return {f.name: getattr(search.config, f.name) for f in dataclasses.fields(search.config)}


def fitness_cases(which):
    target = jnp.asarray(np.linspace(-1.0, 1.0, 9).reshape(3, 3), jnp.float32)
    lo, hi = -5.0 * jnp.ones((3, 3)), 5.0 * jnp.ones((3, 3))
    if "sphere" in which:
        yield "sphere [3,3]", (lambda x: -jnp.sum((x - target) ** 2)), lo, hi, ()
    if "grasp" in which:
        from jaxgrasp.objects import Box
        from jaxgrasp.problem import GraspProblem

        p = GraspProblem()
        box = Box(size=(1.0, 1.0, 6.0), position=(0.0, 0.0, 3.75))
        yield "grasp, long box", p.fitness, p.lower, p.upper, (box,)


def measure(engines, cases, config, generations, repeats):
    rows = []
    for case, fitness, lo, hi, args in cases:
        gens = generations[case]
        compiled, states = {}, {}
        for name, mod in engines.items():
            s = mod.GeneticSearch(fitness, lo, hi, **config)
            key = jax.random.key(0)
            state = s.init(key, *args)
            fn = jax.jit(lambda k, st, *a, s=s, g=gens: s.run(k, g, *a, state=st))
            t0 = time.perf_counter()
            c = fn.lower(key, state, *args).compile()
            compile_s = time.perf_counter() - t0
            cost = c.cost_analysis()
            cost = cost[0] if isinstance(cost, (list, tuple)) else cost
            info = loop_ops(c.as_text(), gens)
            info["ops_gpu_path"] = _gpu_path_ops(mod, s, fn, key, state, args)
            compiled[name], states[name] = c, state
            jax.block_until_ready(c(key, state, *args))
            rows.append(dict(case=case, engine=name, generations=gens, compile_s=compile_s,
                             flops_per_gen=cost.get("flops", float("nan")),
                             bytes_per_gen=cost.get("bytes accessed", float("nan")),
                             times=[], cpu_times=[], **info))
        key = jax.random.key(1)
        for _ in range(repeats):  # interleaved, so that load from other work hits all alike
            for row in rows[-len(engines):]:
                c, st = compiled[row["engine"]], states[row["engine"]]
                t0, p0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(c(key, st, *args))
                row["cpu_times"].append(time.process_time() - p0)
                row["times"].append(time.perf_counter() - t0)
        for row in rows[-len(engines):]:
            row["us_per_gen_min"] = 1e6 * min(row["times"]) / gens
            row["us_per_gen_median"] = 1e6 * float(np.median(row["times"])) / gens
            row["cpu_us_per_gen_min"] = 1e6 * min(row["cpu_times"]) / gens
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", nargs="?", const="main", default=None,
                    help="also measure jaxgrasp/evolve.py of this git revision (default main)")
    ap.add_argument("--cases", default="sphere,grasp")
    ap.add_argument("--generations", type=int, default=500, help="for the trivial fitness")
    ap.add_argument("--grasp-generations", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--ops", action="store_true", help="print the kernel count by opcode")
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args(argv)

    engines = {}
    if args.baseline:
        engines[args.baseline] = load_engine(args.baseline)
    engines["worktree"] = load_engine(None)
    config = paper_config()
    generations = {"sphere [3,3]": args.generations, "grasp, long box": args.grasp_generations}
    rows = measure(engines, list(fitness_cases(args.cases)), config, generations, args.repeats)

    print(f"python {sys.version.split()[0]}, jax {jax.__version__}, {jax.default_backend()}, "
          f"population {config['population_size']}")
    print("| fitness | engine | ops/gen | fusions/gen | ops/gen, GPU path | flops/gen | bytes/gen "
          "| wall us/gen (min) | wall us/gen (median) | CPU-time us/gen (min) |")
    print("|---|---|--:|--:|--:|--:|--:|--:|--:|--:|")
    for r in rows:
        gpu = "same" if r["ops_gpu_path"] is None else r["ops_gpu_path"]
        print(f"| {r['case']} | {r['engine']} | {r['ops']} | {r['fusions']} | {gpu} | "
              f"{r['flops_per_gen']:.3g} | {r['bytes_per_gen']:.3g} | {r['us_per_gen_min']:.0f} "
              f"| {r['us_per_gen_median']:.0f} | {r['cpu_us_per_gen_min']:.0f} |")
    if args.ops:
        for r in rows:
            print(r["case"], r["engine"], r["by_opcode"])
    if args.json:
        from benchmarks import common
        args.json.write_text(json.dumps(dict(machine=common.machine_info(),
                                             versions=common.package_versions(),
                                             config={k: repr(v) for k, v in config.items()},
                                             rows=rows), indent=1))


if __name__ == "__main__":
    main()
