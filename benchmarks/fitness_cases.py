"""Evaluations per second of the paper's fitness for each hand and each object kind, side by
side in one process, with the ratio to the Salisbury hand on the paper's box.

    python -m benchmarks.fitness_cases [--population 4000] [--hands salisbury shadow PATH.xml]
        [--objects box sphere cylinder capsule ellipsoid mesh] [--mesh PATH]
        [--mesh-subdivide N] [--per-rule] [--search-generations G] [--json FILE]

Every case is the CLI's problem for that hand and object (``python -m jaxgrasp.run --hand H
--object K``: the paper's objective, every default rule, the object placed where the hand
reaches), its fitness ``jit(vmap(problem.fitness))`` over ``--population`` random in-range
genomes held with the population on the last axis and with the fitness parameters of the
search (``problem.params_for()``), as the search evaluates them, the object an argument as in
the search.  Per case: compile seconds, the median of
``--repeats`` timed calls, evaluations per second, and the time per evaluation relative to
the first case (the Salisbury hand on the box) and to the same hand on the box, each ratio
from calls of the two in turn (:func:`paired_ratio`: load changes during the run cancel).  The speed
targets: a Shadow-hand evaluation at most 3x a Salisbury one, every object within 3x of the
box.  ``--mesh-subdivide N`` splits every face of ``--mesh`` into four, ``N`` times
(``trimesh``'s midpoint subdivision: the same surface with 4^N times the faces), for a mesh of
a few thousand faces.  ``--per-rule`` adds, per case, the fitness with no feasibility rule
and with each rule alone (rows ``rules=none`` and ``rules=NAME``): where an evaluation's time
goes.  ``--search-generations G`` adds, per case, the whole search: the CLI's search
(population 400, selection, crossover, mutation and fitness) run for ``G`` generations, timed
per evaluation (columns ``search evals/s`` and ``search x first``), the measure of the hand
issue's target (a Shadow-hand search per evaluation within 3x of a Salisbury one).

Results: ``benchmarks/results/fitness-cases_<device>.json`` (``--json`` elsewhere).
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import tempfile
import time

import numpy as np

from benchmarks import common

#: The dimensions of each object kind (in): about the size of the paper's small box.
OBJECT_FLAGS = {
    "box": dict(object="box", size=(1.0, 1.0, 6.0)),
    "sphere": dict(object="sphere", radius=1.0),
    "cylinder": dict(object="cylinder", radius=0.75, height=4.0),
    "capsule": dict(object="capsule", radius=0.75, height=3.0),
    "ellipsoid": dict(object="ellipsoid", size=(2.0, 1.5, 3.0)),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.fitness_cases",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--population", type=int, default=4000, help="genomes per call")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--hands", nargs="+", default=["salisbury", "shadow"],
                   help="hand names or MJCF files (the first one's box is the baseline)")
    p.add_argument("--objects", nargs="+", default=["box", "sphere", "cylinder", "capsule",
                                                    "ellipsoid", "mesh"])
    p.add_argument("--mesh", metavar="PATH", help="the mesh file of the 'mesh' case (metres)")
    p.add_argument("--mesh-subdivide", type=int, default=0, metavar="N",
                   help="subdivide the mesh N times (4^N times the faces)")
    p.add_argument("--per-rule", action="store_true",
                   help="also time the fitness without rules and with each rule alone")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--search-generations", type=int, default=0, metavar="G",
                   help="also time the whole search of G generations per case (0: off)")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def measure(flags: dict, population: int, repeats: int, seed: int, rules=None) -> dict:
    """One case: the CLI's problem of ``flags`` (with ``rules``, a tuple: only those rules),
    its population fitness timed."""
    import jax
    import jax.numpy as jnp

    cfg = common.grasp_config(**flags)
    _, problem, obj, _ = common.grasp_setup(cfg)
    if rules is not None:
        problem = problem.replace(rules=rules)
    lo, hi = np.asarray(problem.lower), np.asarray(problem.upper)
    q = jnp.asarray((lo + np.random.default_rng(seed).random((population, *lo.shape))
                     * (hi - lo)).astype(np.float32))
    # the population on the last axis, as the search evaluates it (jaxgrasp.evolve: XLA:CPU
    # vectorises a genome's small finger and joint axes poorly)
    q = jnp.moveaxis(q, 0, -1)
    # and with the parameters the search uses (params_for: a thick box's cheaper exact area)
    fitness = functools.partial(problem.fitness, params=problem.params_for())
    fn = jax.jit(lambda x, o: jax.vmap(fitness, in_axes=(-1, None))(x, o))
    t0 = time.perf_counter()
    compiled = fn.lower(q, obj).compile()
    compile_s = time.perf_counter() - t0
    call = lambda: jax.block_until_ready(compiled(q, obj))  # noqa: E731
    res = common.time_repeats(call, repeats, 30.0)
    value, feasible = res["result"]
    return {"hand": problem.hand.info.name, "fingers": problem.hand.num_fingers,
            "joints": problem.hand.num_joints, "object": obj.geometry().label,
            "compile_s": compile_s, "median_s": res["median_s"], "times_s": res["times"],
            "evaluations": population, "evals_per_s": population / res["median_s"],
            "finite_fraction": float(np.mean(np.isfinite(np.asarray(value)))),
            "feasible_fraction": float(np.mean(np.asarray(feasible)))}, call


def measure_search(flags: dict, generations: int, repeats: int, seed: int) -> dict:
    """The CLI's whole search of ``flags`` for ``generations`` generations, timed per
    evaluation (the population's initial rounds plus two offspring sets a generation, elites
    not re-evaluated: :func:`benchmarks.common.search_evaluations`)."""
    import jax

    cfg = common.grasp_config(**flags, search=dict(generations=generations))
    _, _, obj, search = common.grasp_setup(cfg)
    key = jax.random.key(seed)
    t0 = time.perf_counter()
    compiled = jax.jit(lambda k, o: search.run(k, generations, o)).lower(key, obj).compile()
    compile_s = time.perf_counter() - t0
    call = lambda: jax.block_until_ready(compiled(key, obj))  # noqa: E731
    res = common.time_repeats(call, repeats, 60.0)
    evals = common.search_evaluations(search.config, generations)
    return {"search_generations": generations, "search_population": search.config.population_size,
            "search_compile_s": compile_s, "search_median_s": res["median_s"],
            "search_times_s": res["times"], "search_evaluations": evals,
            "search_evals_per_s": evals / res["median_s"]}, call


def paired_ratio(reference, call, repeats: int) -> float:
    """Time per call of ``call`` over that of ``reference`` (the same number of evaluations),
    the two called in turn ``repeats`` times (each timed on its second call in a row) and the
    medians compared: a change of the machine's load during the run moves both alike.  1 for
    the reference itself."""
    if call is reference:
        return 1.0
    t_ref, t_call = [], []
    for _ in range(max(repeats, 1)):
        for fn, out in ((reference, t_ref), (call, t_call)):
            fn()  # untimed: the first call after the other case's runs on cold caches
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    return statistics.median(t_call) / statistics.median(t_ref)


def subdivided(path: str, times: int, folder: str) -> str:
    """``path`` with each face split into four ``times`` times, written as OBJ into ``folder``."""
    import trimesh

    mesh = trimesh.load(path, force="mesh")
    for _ in range(times):
        mesh = mesh.subdivide()
    out = os.path.join(folder, f"{os.path.splitext(os.path.basename(path))[0]}_x{4 ** times}.obj")
    mesh.export(out)
    print(f"{path}: subdivided {times} times, {len(mesh.faces)} faces", flush=True)
    return out


def show(row: dict) -> None:
    search = (f" {row['search_evals_per_s']:14.3g} {row['search_ratio_vs_first']:14.2f}"
              if "search_evals_per_s" in row else "")
    print(f"{row['hand']:<12} {row['fingers']:>2} x {row['joints']:<2} "
          f"{row['object'][:34]:<34} {row['compile_s']:9.2f} "
          f"{row['evals_per_s']:11.3g} {row['time_ratio_vs_first']:8.2f} "
          f"{row['time_ratio_vs_hand_box'] or float('nan'):6.2f}{search}", flush=True)


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.mesh and args.mesh_subdivide > 0:
        args.mesh = subdivided(args.mesh, args.mesh_subdivide, tempfile.mkdtemp())
    rows = []
    hand_box = {}  # hand -> its box case's timed call
    first = first_search = None  # the first case's timed calls: every ratio's reference
    path = args.json or common.result_path("fitness-cases")
    result = {"benchmark": "fitness-cases", "population": args.population, "mesh": args.mesh,
              "repeats": args.repeats, "rows": rows}
    print(f"{'hand':<12} {'F x J':>6} {'object':<34} {'compile s':>9} {'evals/s':>11} "
          f"{'x first':>8} {'x box':>6}"
          + (f" {'search evals/s':>14} {'search x first':>14}" if args.search_generations else ""))
    for hand in args.hands:
        for kind in args.objects:
            if kind == "mesh" and not args.mesh:
                continue
            flags = dict(OBJECT_FLAGS.get(kind, {}), hand=hand)
            if kind == "mesh":
                flags.update(object="mesh", mesh=args.mesh)
            row, call = measure(flags, args.population, args.repeats, args.seed)
            row["case"] = f"{hand}/{kind}"
            first = first or call
            row["time_ratio_vs_first"] = paired_ratio(first, call, args.repeats)
            if kind == "box":
                hand_box[hand] = call
            row["time_ratio_vs_hand_box"] = (paired_ratio(hand_box[hand], call, args.repeats)
                                             if hand in hand_box else None)
            if args.search_generations:
                found, search_call = measure_search(flags, args.search_generations,
                                                    args.repeats, args.seed)
                row.update(found)
                first_search = first_search or search_call
                row["search_ratio_vs_first"] = paired_ratio(first_search, search_call,
                                                            args.repeats)
            rows.append(row)
            show(row)
            common.finish(result, path, quiet=True)  # each row kept if the run is cut short
            if args.per_rule:
                from jaxgrasp.rules import DEFAULT_RULES

                for rule in ("none", *DEFAULT_RULES):
                    sub, sub_call = measure(flags, args.population, args.repeats, args.seed,
                                            rules=() if rule == "none" else (rule,))
                    sub["case"] = f"{hand}/{kind}/rules={rule}"
                    sub["object"] = f"rules={rule}"
                    sub["time_ratio_vs_first"] = paired_ratio(first, sub_call, args.repeats)
                    sub["time_ratio_vs_hand_box"] = (
                        paired_ratio(hand_box[hand], sub_call, args.repeats)
                        if hand in hand_box else None)
                    rows.append(sub)
                    show(sub)
    return common.finish(result, path)


if __name__ == "__main__":
    main()
