"""Where the grasp fitness spends its time: ``jit(vmap(problem.fitness))`` and each part alone.

    python -m benchmarks.experiments.profile_fitness [--batch 796 40000] [--repeats 200]

An untested investigation (see README.md here): it copies the engine's private way of
evaluating a population, so it may drift from the engine.

Times the full default :class:`~jaxgrasp.problem.GraspProblem` fitness (with the
``FitnessParams.thick_box`` promise the CLI makes for this box) on random genomes
(uniform in the joint limits) and, separately, the forward kinematics alone, every term alone
(no rules) and every rule alone (no terms).  Each row is the median (and the minimum) over
many repeats of one compiled call, since other processes may load the machine; the table
gives the time per call and per genome.  The parts share the kinematics and the tip
geometry, so they do not add up to the full fitness.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

from jaxgrasp import fitness as fit
from jaxgrasp.objects import Box
from jaxgrasp.problem import GraspProblem

BOX = Box(size=(2.0, 1.5, 1.0), position=(0.0, 0.0, 3.2))


def _time(fn, args, repeats: int):
    out = fn(*args)
    jax.block_until_ready(out)  # compile + warm up
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times), min(times)


def _population_fitness(problem):
    """The population fitness as the engine compiles it (``GeneticSearch._evaluate``): the
    population axis last, outputs stored once."""
    def fn(q, box):
        genomes = jnp.moveaxis(q, 0, -1)
        return jax.lax.optimization_barrier(
            jax.vmap(problem.fitness, in_axes=(-1, None))(genomes, box))
    return jax.jit(fn)


def _cases(thick: bool):
    params = fit.FitnessParams(thick_box=thick)
    full = GraspProblem(params=params)
    yield "fitness (all terms + rules)", full
    yield "kinematics only", GraspProblem(
        params=params, objective={}, rules=(),
        extra_terms={"fk": lambda c: jnp.sum(c.kin.segment_ends)
                     + jnp.sum(c.kin.distal_directions)})
    yield "terms only (no rules)", GraspProblem(params=params, rules=())
    yield "rules only (no terms)", GraspProblem(params=params, objective={})
    for name in fit.TERMS:
        if name in full.weights:
            yield f"  term {name}", GraspProblem(params=params, objective={name: 1.0}, rules=())
    for name in fit.DEFAULT_RULES:
        yield f"  rule {name}", GraspProblem(params=params, objective={}, rules=(name,))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[796, 40000])
    ap.add_argument("--repeats", type=int, default=200,
                    help="repeats at the first batch size (scaled down for larger batches)")
    ap.add_argument("--only-full", action="store_true", help="time the full fitness only")
    ap.add_argument("--six-faces", action="store_true",
                    help="without the FitnessParams.thick_box promise (the CLI makes it for "
                         "this box): the general six-face sphere area")
    args = ap.parse_args()
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}")
    cases = list(_cases(thick=not args.six_faces))
    if args.only_full:
        cases = cases[:1]
    for batch in args.batch:
        problem = cases[0][1]
        q = jax.random.uniform(jax.random.key(0), (batch, *problem.genome_shape),
                               minval=problem.lower, maxval=problem.upper)
        repeats = max(5, int(args.repeats * min(1.0, 796 / batch)))
        print(f"\nbatch {batch}, {repeats} repeats   {'median ms':>10} {'min ms':>8} "
              f"{'us/genome':>10}")
        for label, p in cases:
            med, best = _time(_population_fitness(p), (q, BOX), repeats)
            print(f"{label:34s} {med * 1e3:10.3f} {best * 1e3:8.3f} {med / batch * 1e6:10.3f}")


if __name__ == "__main__":
    main()
