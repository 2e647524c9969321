"""Throughput of the paper's full grasp search in jaxgrasp, and of the alternatives.

    python -m benchmarks.throughput                 # full mode (long on a small CPU)
    python -m benchmarks.throughput --quick         # CI-sized: fewer generations, smaller B
    python -m benchmarks.throughput --quick --tiny  # seconds: a smoke test of the script
    python -m benchmarks.throughput --batch 1 1024 8192 --batch-generations 5000   # a GPU

Every case uses the paper's full fitness (sphere area, triangle area, angle spread, contact
planes, raccoon angle and every feasibility rule) of the Salisbury hand and the long box
(``benchmarks.common.grasp_setup()``: the CLI's default Example-1 setup). Cases:

1. ``paper``: one search, population 400, ``--paper-generations`` generations (5000), over
   which the mutation scale anneals (``python -m jaxgrasp.run --generations G``).
2. ``fitness``: the fitness alone, vmapped over populations ``--populations``.
3. ``batch``: ``B`` independent searches at once (``--batch``), ``--batch-generations`` each;
   timed through ``jaxgrasp.evolve.run_batch`` (default ``chunk_size="auto"``: one vmap on a
   GPU, chunks of 8 searches on a CPU; it caches its compiled function, so the first call's
   extra time is reported as the compile time).

Baselines, in the same process on the same genomes and fitness definition: a vectorised NumPy
GA (``benchmarks.numpy_baseline``), DEAP with per-individual evaluation
(``benchmarks.deap_baseline``) and evosax's SimpleGA (``benchmarks.evosax_baseline``,
optional). NumPy and DEAP run fewer generations (``--numpy-generations`` etc.) and their time
is extrapolated per generation to the jaxgrasp case's generation count: each printed row says
so. Before timing, the NumPy fitness is checked against jaxgrasp's on random genomes, a few
hand-picked ones and the final population of the warm-up run.

Wall times are medians of ``--repeats`` runs after a warm-up run (fewer when a case's
``--case-budget`` seconds are spent); compile time is that of ``jit(...).lower().compile()``.
Peak memory: the largest resident set size sampled during the case (process-wide), the
process's ``ru_maxrss`` after it and, on a GPU, ``memory_stats()['peak_bytes_in_use']``
(a process-wide high-water mark as well).

Results: ``benchmarks/results/throughput_<device>.json`` (``throughput-quick_<device>.json``
with ``--quick``; ``--tiny`` writes only to ``--json``), ``<device>`` ``cpu`` or the GPU's
short name (``h100``); each run overwrites its file.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchmarks import common

PAPER_GENERATIONS = 5000
# mode -> defaults
DEFAULTS = {
    "full": dict(paper_generations=5000, populations=[400, 4000, 40000, 400000],
                 batch=[1, 8, 64, 1024], batch_generations=20, numpy_generations=300,
                 numpy_batch_generations=3, deap_generations=8, evosax_generations=5000,
                 repeats=3, case_budget=60.0),
    "quick": dict(paper_generations=500, populations=[400, 4000, 40000],
                  batch=[1, 8, 64], batch_generations=20, numpy_generations=50,
                  numpy_batch_generations=3, deap_generations=2, evosax_generations=500,
                  repeats=3, case_budget=15.0),
    "tiny": dict(paper_generations=5, populations=[400], batch=[2], batch_generations=3,
                 numpy_generations=3, numpy_batch_generations=2, deap_generations=1,
                 evosax_generations=5, repeats=1, case_budget=2.0),
}

TARGETS_CPU = {"numpy_paper_speedup": 10.0, "deap_paper_speedup": 300.0,
               "numpy_batch_evals_ratio": 20.0}
TARGETS_GPU = {"paper_run_s": 0.15, "evals_per_s": 2e9, "b1024_g5000_s": 1.5}


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.throughput",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="CI-sized settings (see --help)")
    p.add_argument("--tiny", action="store_true",
                   help="seconds-long smoke-test settings (implies --quick)")
    p.add_argument("--json", metavar="FILE",
                   help="write the results as JSON here (default: see the module docstring)")
    p.add_argument("--cases", default="paper,fitness,batch",
                   help="comma-separated subset of paper,fitness,batch")
    p.add_argument("--paper-generations", type=int)
    p.add_argument("--populations", type=int, nargs="+", help="fitness-alone populations")
    p.add_argument("--batch", type=int, nargs="+", help="numbers B of searches at once")
    p.add_argument("--batch-generations", type=int)
    p.add_argument("--numpy-generations", type=int,
                   help="generations of the NumPy paper run (extrapolated per generation)")
    p.add_argument("--numpy-batch-generations", type=int)
    p.add_argument("--numpy-batch-max", type=int, default=None,
                   help="largest B for the NumPy batch baseline (default: every B)")
    p.add_argument("--numpy-fitness-max", type=int, default=None,
                   help="largest population for the NumPy fitness baseline (default: all)")
    p.add_argument("--numpy-dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--deap-generations", type=int)
    p.add_argument("--evosax-generations", type=int)
    p.add_argument("--no-numpy", action="store_true")
    p.add_argument("--no-deap", action="store_true")
    p.add_argument("--no-evosax", action="store_true")
    p.add_argument("--repeats", type=int)
    p.add_argument("--case-budget", type=float,
                   help="seconds of timed repeats per case before stopping early")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    mode = "tiny" if args.tiny else ("quick" if args.quick else "full")
    for k, v in DEFAULTS[mode].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.mode = mode
    args.cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [c for c in args.cases if c not in ("paper", "fitness", "batch")]
    if bad:
        p.error(f"unknown cases {bad}")
    return args


# ---------------------------------------------------------------------------------------------
def _ga_config(cfg, search):
    from benchmarks.numpy_baseline import GAConfig

    s = cfg.search
    if (s.crossover, s.mutation, s.bounds, s.crossover_groups) != ("subtree", "gaussian",
                                                                   "reflect", 1):
        raise SystemExit("the NumPy/DEAP baselines implement subtree crossover of one group, "
                         "Gaussian mutation and reflection only")
    return GAConfig(population_size=s.population_size, num_elites=s.num_elites,
                    tournament_size=s.tournament_size, crossover_rate=s.crossover_rate,
                    crossover_groups=s.crossover_groups, mutation_rate=s.mutation_rate,
                    mutation_scale=s.mutation_scale,
                    mutation_scale_final=cfg.mutation_scale_final,
                    schedule_steps=max(cfg.generations, 1),
                    init_rounds=search.config.init_rounds)


def equality_check(problem, box, pb, extra_genomes=None, n_random=2000, seed=123):
    """NumPy fitness vs jaxgrasp's on random genomes (+ hand-picked + ``extra_genomes``)."""
    import jax
    import jax.numpy as jnp

    from benchmarks import numpy_baseline as nb

    lo, hi = np.asarray(problem.lower, np.float64), np.asarray(problem.upper, np.float64)
    rng = np.random.default_rng(seed)
    rand = lo + rng.random((n_random, *lo.shape)) * (hi - lo)
    picked = [np.zeros_like(lo), lo, hi, 0.5 * (lo + hi), np.clip(np.zeros_like(lo), lo, hi)]
    # a hand-made pinch: fingers flexed towards the thumb
    pinch = np.array([[0.0, 0.4, 1.2], [0.0, 0.4, 1.2], [0.0, 0.4, 1.2]])
    picked.append(np.clip(pinch, lo, hi))
    parts = [rand, np.stack(picked)]
    if extra_genomes is not None:
        parts.append(np.asarray(extra_genomes, np.float64).reshape(-1, *lo.shape))
    q = np.concatenate(parts).astype(np.float32)
    fj = jax.jit(jax.vmap(problem.fitness, in_axes=(0, None)))
    vj, okj = (np.asarray(x) for x in fj(jnp.asarray(q), box))
    vn, okn = nb.fitness(pb, q)
    vn = vn.astype(np.float64)
    err = np.abs(vn - vj)
    tol = 1e-4 * np.maximum(1.0, np.abs(vj))
    flag_mismatch = int(np.sum(okn != okj))
    out = {
        "genomes": int(len(q)), "random": n_random, "hand_picked": len(picked),
        "from_search": int(len(q) - n_random - len(picked)),
        "feasible_jax": int(okj.sum()), "feasible_numpy": int(okn.sum()),
        "max_abs_diff": float(err.max()),
        "max_rel_diff": float(np.max(err / np.maximum(1.0, np.abs(vj)))),
        "values_over_tolerance": int(np.sum(err > tol)),
        "feasibility_mismatches": flag_mismatch,
        "feasibility_mismatch_fraction": flag_mismatch / len(q),
        "numpy_dtype": np.dtype(pb.dtype).name,
    }
    # the DEAP evaluation is the NumPy fitness on one genome at a time: check a few
    one = np.array([float(nb.fitness(pb, g[None])[0][0]) for g in q[:50]])
    out["deap_single_genome_max_abs_diff"] = float(np.max(np.abs(one - vj[:50])))
    out["ok"] = (out["values_over_tolerance"] == 0
                 and out["feasibility_mismatch_fraction"] <= 1e-3
                 and out["deap_single_genome_max_abs_diff"] < 1e-4)
    return out


class Recorder:
    def __init__(self):
        self.cases = []

    def add(self, **row):
        row.setdefault("ru_maxrss_bytes", common.ru_maxrss_bytes())
        dev = common.device_peak_bytes()
        if dev is not None:
            row.setdefault("device_peak_bytes_in_use", dev)
        self.cases.append(row)
        _print_row(row)
        return row


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


HEADER = (f"{'case':8} {'impl':22} {'size':>18} {'gens':>6} {'compile_s':>9} {'wall_s':>10} "
          f"{'n':>2} {'evals/s':>10} {'peakRSS':>8} {'vs jaxgrasp':>11}  note")


def _print_row(r):
    size = r.get("size_label", "")
    peak = r.get("peak_rss_bytes")
    ratio = r.get("time_ratio_vs_jaxgrasp")
    ratio_s = "-" if ratio is None else f"{ratio:.1f}x slower" if ratio >= 1 else \
        f"{1 / ratio:.1f}x faster"
    if r["impl"] == "jaxgrasp":
        ratio_s = "1"
    print(f"{r['case']:8} {r['impl']:22} {size:>18} {r.get('generations', '') or '':>6} "
          f"{_fmt(r.get('compile_s'), '9.2f')} {_fmt(r.get('wall_s'), '10.4f')} "
          f"{len(r.get('times_s', [])):>2} {_fmt(r.get('evals_per_s'), '10.3g')} "
          f"{_fmt(None if peak is None else peak / 2**20, '7.0f')}M {ratio_s:>11}  "
          f"{r.get('note', '')}", flush=True)


def _compile(fn, *args):
    import jax

    jitted = jax.jit(fn)
    t = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t


# ---------------------------------------------------------------------------------------------
def case_paper(args, rec, cfg, problem, box, search, pb, ga, equality):
    import jax

    from benchmarks import deap_baseline as db
    from benchmarks import numpy_baseline as nb

    g = args.paper_generations
    key = jax.random.key(args.seed)
    size = f"B=1 N={ga.population_size}"
    evals = common.search_evaluations(ga, g)
    with common.PeakRSS() as mem:
        compiled, compile_s = _compile(lambda k, b: search.run(k, g, b), key, box)
        res = common.time_repeats(lambda: jax.block_until_ready(compiled(key, box)),
                                  args.repeats, args.case_budget)
    final = res["result"]
    equality.update(equality_check(problem, box, pb,
                                   extra_genomes=np.asarray(final.state.population)))
    _print_equality(equality)
    jax_row = rec.add(case="paper", impl="jaxgrasp", size_label=size, generations=g,
                      compile_s=compile_s, first_run_s=res["first_s"], wall_s=res["median_s"],
                      times_s=res["times"], evaluations=evals,
                      evals_per_s=evals / res["median_s"],
                      best_fitness=float(final.best_fitness),
                      peak_rss_bytes=mem.peak, note="lax.scan of GeneticSearch.step")
    t_jax = jax_row["wall_s"]

    if not args.no_numpy:
        gn = min(args.numpy_generations, g)
        with common.PeakRSS() as mem:
            res = common.time_repeats(
                lambda: _timed_ga(lambda: nb.run_ga(pb, gn, seed=args.seed, cfg=ga)),
                args.repeats, args.case_budget)
        (init_s, total_s, r), times = res["result"], res["times"]
        per_gen = [(t - init_s) / max(gn, 1) for t in times]
        wall = init_s + float(np.median(per_gen)) * g
        rec.add(case="paper", impl=f"numpy ({np.dtype(pb.dtype).name})", size_label=size,
                generations=g, measured_generations=gn, wall_s=wall, times_s=times,
                evaluations=evals, evals_per_s=evals / wall,
                time_ratio_vs_jaxgrasp=wall / t_jax, best_fitness=float(r.best_fitness[0]),
                peak_rss_bytes=mem.peak,
                note=f"ran {gn} gens, extrapolated per generation to {g}"
                if gn != g else "")
    if not args.no_deap:
        gd = min(args.deap_generations, g)
        with common.PeakRSS() as mem:
            res = common.time_repeats(
                lambda: _timed_deap(lambda: db.run_deap(pb, gd, seed=args.seed, cfg=ga)),
                1, args.case_budget, warmup=False)
        (init_s, total_s, r), times = res["result"], res["times"]
        per_gen = (total_s - init_s) / max(gd, 1)
        wall = init_s + per_gen * g
        rec.add(case="paper", impl="deap (per-individual)", size_label=size, generations=g,
                measured_generations=gd, wall_s=wall, times_s=times, evaluations=evals,
                evals_per_s=evals / wall, time_ratio_vs_jaxgrasp=wall / t_jax,
                peak_rss_bytes=mem.peak,
                note=f"ran {gd} gens once, extrapolated per generation to {g}")
    if not args.no_evosax:
        from benchmarks import evosax_baseline as eb

        if not eb.AVAILABLE:
            print("evosax not installed: skipped")
        else:
            ge = min(args.evosax_generations, g)
            with common.PeakRSS() as mem:
                run, ev_evals = eb.make_runner(problem, ge, ga.population_size,
                                               schedule_steps=ga.schedule_steps)
                t = time.perf_counter()
                compiled_e = run.lower(key, box).compile()
                compile_e = time.perf_counter() - t
                res = common.time_repeats(lambda: jax.block_until_ready(compiled_e(key, box)),
                                          args.repeats, args.case_budget)
            eps = ev_evals / res["median_s"]
            # evosax evaluates N genomes per generation (jaxgrasp 2 (N - elites)): compare the
            # time of a run of g generations, and the evaluation rate
            wall = res["median_s"] * g / ge
            rec.add(case="paper", impl="evosax SimpleGA", size_label=size, generations=g,
                    measured_generations=ge, compile_s=compile_e, first_run_s=res["first_s"],
                    wall_s=wall, times_s=res["times"], evaluations=ev_evals * g // ge,
                    evals_per_s=eps, time_ratio_vs_jaxgrasp=wall / t_jax,
                    evals_ratio_jaxgrasp_over=jax_row["evals_per_s"] / eps,
                    best_fitness=float(res["result"][0]), peak_rss_bytes=mem.peak,
                    note=f"{ga.population_size} evals/gen (jaxgrasp "
                    f"{2 * (ga.population_size - ga.num_elites)})"
                    + (f"; ran {ge} gens, scaled to {g}" if ge != g else ""))


def _timed_ga(fn):
    """Run the NumPy GA; returns ``(init_seconds, total_seconds, result)``."""
    t0 = time.perf_counter()
    r = fn()
    return r.init_seconds, time.perf_counter() - t0, r


def _timed_deap(fn):
    t0 = time.perf_counter()
    r = fn()
    return r[3], time.perf_counter() - t0, r


def case_fitness(args, rec, problem, box, pb):
    import jax
    import jax.numpy as jnp

    from benchmarks import numpy_baseline as nb

    lo, hi = np.asarray(problem.lower), np.asarray(problem.upper)
    rng = np.random.default_rng(args.seed)
    fj = lambda q, b: jax.vmap(problem.fitness, in_axes=(0, None))(q, b)
    for n in args.populations:
        q = (lo + rng.random((n, *lo.shape)) * (hi - lo)).astype(np.float32)
        qj = jax.device_put(jnp.asarray(q))
        size = f"P={n}"
        with common.PeakRSS() as mem:
            compiled, compile_s = _compile(fj, qj, box)
            res = common.time_repeats(lambda c=compiled, x=qj: jax.block_until_ready(c(x, box)),
                                      max(args.repeats, 5), args.case_budget)
        row = rec.add(case="fitness", impl="jaxgrasp", size_label=size, compile_s=compile_s,
                      first_run_s=res["first_s"], wall_s=res["median_s"], times_s=res["times"],
                      evaluations=n, evals_per_s=n / res["median_s"], peak_rss_bytes=mem.peak,
                      note="jit(vmap(GraspProblem.fitness))")
        if not args.no_numpy and (args.numpy_fitness_max is None or n <= args.numpy_fitness_max):
            with common.PeakRSS() as mem:
                res = common.time_repeats(lambda x=q: nb.fitness(pb, x), max(args.repeats, 5),
                                          args.case_budget)
            rec.add(case="fitness", impl=f"numpy ({np.dtype(pb.dtype).name})", size_label=size,
                    wall_s=res["median_s"], times_s=res["times"], evaluations=n,
                    evals_per_s=n / res["median_s"],
                    time_ratio_vs_jaxgrasp=res["median_s"] / row["wall_s"],
                    peak_rss_bytes=mem.peak, note="vectorised over the population")
        if not args.no_deap and n == args.populations[0]:
            m = min(n, 400)
            with common.PeakRSS() as mem:
                res = common.time_repeats(lambda x=q[:m]: [nb.fitness(pb, g[None]) for g in x],
                                          args.repeats, args.case_budget)
            t = res["median_s"] * n / m
            rec.add(case="fitness", impl="numpy 1 genome/call", size_label=size, wall_s=t,
                    times_s=res["times"], evaluations=n, evals_per_s=n / t,
                    time_ratio_vs_jaxgrasp=t / row["wall_s"], peak_rss_bytes=mem.peak,
                    note=f"DEAP's evaluate (loop over {m} genomes)")


def _chunk_label(search, b):
    import jax

    from jaxgrasp.evolve import auto_chunk_size
    per_device = -(-b // len(jax.local_devices()))
    chunk = auto_chunk_size(search, per_device)
    return "one vmap" if chunk >= per_device else f"chunks of {chunk}"


def case_batch(args, rec, problem, box, search, pb, ga):
    import jax

    from benchmarks import numpy_baseline as nb
    from jaxgrasp.evolve import run_batch

    g = args.batch_generations
    for b in args.batch:
        keys = jax.random.split(jax.random.key(args.seed), b)
        size = f"B={b} N={ga.population_size}"
        evals = b * common.search_evaluations(ga, g)
        with common.PeakRSS() as mem:
            call = lambda k=keys: jax.block_until_ready(
                run_batch(search, k, box, num_generations=g, in_axes=None).best_fitness)
            t0 = time.perf_counter()
            call()  # compiles (run_batch caches the compiled function per setting)
            first_s = time.perf_counter() - t0
            res = common.time_repeats(call, args.repeats, args.case_budget)
        compile_s = max(first_s - res["median_s"], 0.0)
        eps = evals / res["median_s"]
        t5000 = b * common.search_evaluations(ga, PAPER_GENERATIONS) / eps
        row = rec.add(case="batch", impl="jaxgrasp", size_label=size, batch=b, generations=g,
                      compile_s=compile_s, first_run_s=res["first_s"], wall_s=res["median_s"],
                      times_s=res["times"], evaluations=evals, evals_per_s=eps,
                      extrapolated_5000_generations_s=t5000, peak_rss_bytes=mem.peak,
                      note=f"run_batch (chunk_size auto: {_chunk_label(search, b)})"
                      + (f"; 5000 gens ~ {t5000:.3g} s" if g != PAPER_GENERATIONS else ""))
        if args.no_numpy or (args.numpy_batch_max is not None and b > args.numpy_batch_max):
            continue
        gn = min(args.numpy_batch_generations, g)
        with common.PeakRSS() as mem:
            res = common.time_repeats(
                lambda gn=gn, b=b: _timed_ga(lambda: nb.run_ga(
                    pb, gn, seed=args.seed, batch=b, cfg=ga, record_history=False)),
                args.repeats, args.case_budget, warmup=False)
        (init_s, _, _), times = res["result"], res["times"]
        per_gen = float(np.median([(t - init_s) / max(gn, 1) for t in times]))
        wall = init_s + per_gen * g
        eps_np = evals / wall
        rec.add(case="batch", impl=f"numpy ({np.dtype(pb.dtype).name})", size_label=size,
                batch=b, generations=g, measured_generations=gn, wall_s=wall, times_s=times,
                evaluations=evals, evals_per_s=eps_np, time_ratio_vs_jaxgrasp=wall /
                row["wall_s"], evals_ratio_jaxgrasp_over=eps / eps_np, peak_rss_bytes=mem.peak,
                note=f"[B, N, D] arrays; ran {gn} gens, extrapolated to {g}")


# ---------------------------------------------------------------------------------------------
def _print_equality(eq):
    print(f"\nequality check (NumPy {eq['numpy_dtype']} fitness vs jaxgrasp, {eq['genomes']} "
          f"genomes: {eq['random']} random, {eq['hand_picked']} hand-picked, "
          f"{eq['from_search']} from the search's final population):\n"
          f"  max |diff| {eq['max_abs_diff']:.3g}, max rel {eq['max_rel_diff']:.3g}, "
          f"over 1e-4 tolerance: {eq['values_over_tolerance']}; feasible jax/numpy "
          f"{eq['feasible_jax']}/{eq['feasible_numpy']}, flag mismatches "
          f"{eq['feasibility_mismatches']}; DEAP single-genome max |diff| "
          f"{eq['deap_single_genome_max_abs_diff']:.3g} -> {'OK' if eq['ok'] else 'FAILED'}\n",
          flush=True)


def targets(rows, is_gpu):
    def find(case, impl_prefix, **kw):
        return [r for r in rows if r["case"] == case and r["impl"].startswith(impl_prefix)
                and all(r.get(k) == v for k, v in kw.items())]

    out = []

    def add(name, measured, target, met, detail):
        out.append({"target": name, "measured": measured, "goal": target,
                    "met": None if measured is None else bool(met), "detail": detail})

    jp = find("paper", "jaxgrasp")
    if not is_gpu:
        t = TARGETS_CPU
        for impl, key, label in (("numpy", "numpy_paper_speedup", "NumPy"),
                                 ("deap", "deap_paper_speedup", "DEAP")):
            b = find("paper", impl)
            r = b[0]["time_ratio_vs_jaxgrasp"] if (b and jp) else None
            add(f"CPU paper run >= {t[key]:g}x faster than {label}", r, t[key],
                r is not None and r >= t[key],
                f"{b[0]['wall_s']:.3g} s vs {jp[0]['wall_s']:.3g} s, "
                f"{jp[0]['generations']} gens" if r is not None else "not measured")
        nb_rows = [r for r in find("batch", "numpy") if r.get("evals_ratio_jaxgrasp_over")]
        if nb_rows:
            big = max(nb_rows, key=lambda r: r["batch"])
            ratios = ", ".join(f"B={r['batch']}: {r['evals_ratio_jaxgrasp_over']:.1f}x"
                               for r in nb_rows)
            add(f"CPU batches: >= {t['numpy_batch_evals_ratio']:g}x NumPy's evaluations/s",
                big["evals_ratio_jaxgrasp_over"], t["numpy_batch_evals_ratio"],
                big["evals_ratio_jaxgrasp_over"] >= t["numpy_batch_evals_ratio"],
                f"at the largest B={big['batch']} ({ratios})")
        else:
            add("CPU batches: >= 20x NumPy's evaluations/s", None, 20.0, False, "not measured")
    t = TARGETS_GPU
    if not is_gpu:
        for name in ("GPU paper run < 0.15 s", "GPU >= 2e9 evaluations/s on a full batch",
                     "GPU 1024 x 400 x 5000 in < 1.5 s"):
            add(name, None, None, False, "n/a: no GPU in this run")
        return out
    if jp:
        r = jp[0]
        t5 = r["wall_s"] * _scale_gens(r["generations"])
        add("GPU paper run < 0.15 s", t5, t["paper_run_s"], t5 < t["paper_run_s"],
            f"{r['wall_s']:.4g} s for {r['generations']} gens"
            + ("" if r["generations"] == PAPER_GENERATIONS else ", scaled to 5000"))
    jb = find("batch", "jaxgrasp")
    if jb:
        best = max(jb, key=lambda r: r["evals_per_s"])
        add("GPU >= 2e9 evaluations/s on a full batch", best["evals_per_s"], t["evals_per_s"],
            best["evals_per_s"] >= t["evals_per_s"], f"best at B={best['batch']}")
        b1024 = [r for r in jb if r["batch"] == 1024]
        if b1024:
            r = b1024[0]
            add("GPU 1024 x 400 x 5000 in < 1.5 s", r["extrapolated_5000_generations_s"],
                t["b1024_g5000_s"], r["extrapolated_5000_generations_s"] < t["b1024_g5000_s"],
                f"{r['wall_s']:.4g} s for {r['generations']} gens"
                + ("" if r["generations"] == PAPER_GENERATIONS else ", extrapolated to 5000"))
        else:
            add("GPU 1024 x 400 x 5000 in < 1.5 s", None, t["b1024_g5000_s"], False,
                "B=1024 not in --batch")
    return out


def _scale_gens(g):
    return PAPER_GENERATIONS / g if g else float("nan")


def _print_targets(ts):
    print("\ntargets (reported, not asserted):")
    for t in ts:
        status = "n/a" if t["met"] is None else ("met" if t["met"] else "NOT met")
        m = "-" if t["measured"] is None else f"{t['measured']:.3g}"
        print(f"  [{status:7}] {t['target']}: measured {m} ({t['detail']})")


def main(argv=None) -> dict:
    args = parse_args(argv)
    import jax

    from benchmarks import numpy_baseline as nb

    # the CLI's default job, its mutation schedule spanning the paper case's generations
    cfg = common.grasp_config(search=dict(generations=args.paper_generations))
    cfg, problem, box, search = common.grasp_setup(cfg)
    pb = nb.make_problem(problem, box, dtype=np.dtype(args.numpy_dtype).type)
    ga = _ga_config(cfg, search)
    is_gpu = jax.default_backend() == "gpu"
    machine = common.machine_info()
    print(f"machine: {machine['cpu_model']}, {machine['cpu_count']} CPUs, jax backend "
          f"{machine['jax_backend']} {machine['devices']}; python {machine['python']}")
    print(f"mode {args.mode}: paper {args.paper_generations} gens; fitness P={args.populations}; "
          f"batch B={args.batch} x {args.batch_generations} gens; NumPy {args.numpy_generations}"
          f"/{args.numpy_batch_generations} gens, DEAP {args.deap_generations} gens "
          f"(extrapolated per generation); median of up to {args.repeats} runs after a warm-up")
    if args.mode != "full":
        print(f"NOTE: {args.mode} mode uses fewer generations and smaller batches than the "
              "paper's run (5000 generations) and the full case list.")
    print()
    print(HEADER, flush=True)
    rec = Recorder()
    equality = {}
    t0 = time.perf_counter()
    if "paper" in args.cases:
        case_paper(args, rec, cfg, problem, box, search, pb, ga, equality)
    else:
        equality.update(equality_check(problem, box, pb))
        _print_equality(equality)
    if "fitness" in args.cases:
        case_fitness(args, rec, problem, box, pb)
    if "batch" in args.cases:
        case_batch(args, rec, problem, box, search, pb, ga)
    ts = targets(rec.cases, is_gpu)
    _print_targets(ts)
    if not equality.get("ok", False):
        print("WARNING: the NumPy fitness does not match jaxgrasp's (see the equality check)")
    out = {
        "benchmark": "jaxgrasp throughput",
        "mode": args.mode,
        "machine": machine,
        "versions": common.package_versions(),
        "settings": {k: v for k, v in vars(args).items() if k != "json"},
        "problem": {"hand": cfg.hand, "box_size": list(cfg.size),
                    "box_position": list(cfg.position), "population": ga.population_size,
                    "elites": ga.num_elites, "offspring_evaluations_per_generation":
                    2 * (ga.population_size - ga.num_elites),
                    "initial_evaluations": ga.population_size * (1 + ga.init_rounds),
                    "fitness_terms": list(problem.weights), "rules": list(problem.rules),
                    "fitness_params": {k: (v if isinstance(v, (bool, tuple, type(None)))
                                           else float(v))
                                       for k, v in problem.params._asdict().items()}},
        "equality_check": equality,
        "cases": rec.cases,
        "targets": ts,
        "total_seconds": time.perf_counter() - t0,
        "notes": [
            "wall_s: median of the timed runs after one warm-up run (jaxgrasp, NumPy fitness);"
            " NumPy/DEAP GA times are extrapolated per generation from shorter runs "
            "(measured_generations) to the case's generations.",
            "evaluations include the initial population (N x (1 + init_rounds)); jaxgrasp "
            "evaluates max(N, offspring) draws a round (in its generation loop) and uses N.",
            "peak_rss_bytes: largest process RSS sampled during the case (includes the JAX "
            "runtime and earlier cases' memory); ru_maxrss_bytes: process high-water mark.",
            "The machine may be shared: see machine.load_average_at_start.",
        ],
    }
    path = args.json or (None if args.mode == "tiny" else common.result_path(
        "throughput", "quick" if args.mode == "quick" else ""))
    if path:
        common.write_json(path, out)
        print(f"\nwrote {path}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
