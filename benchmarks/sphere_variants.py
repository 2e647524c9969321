"""Side by side: the forms of the sphere-area term, in the paper's GA and in the fitness alone.

    python -m benchmarks.sphere_variants [--generations 2000] [--sizes 400 400000] [--json F]

The term is computed per finger, with a ``lax.cond`` on the box choosing the near-face form
(every half extent >= every sphere radius) or the six-face form
(``jaxgrasp.fitness._sphere_areas``). This script times, on whatever device
jax uses, the paper run (population 400, ``--generations``, microseconds per generation) and
the population fitness at ``--sizes`` (evaluations per second) for: ``default`` (what the
library runs on this device), ``cond`` (the cond form forced), ``six`` (the six-face form
forced) and ``array`` (the earlier ``[F, 6]`` array form). Use it to decide the GPU's form.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from benchmarks import common
from benchmarks.profile_engine import paper_config
from jaxgrasp import fitness as fit
from jaxgrasp.evolve import GeneticSearch
from jaxgrasp.objects import Box
from jaxgrasp.problem import GraspProblem

BOX = Box(size=(1.0, 1.0, 6.0), position=(0.0, 0.0, 3.75))


def _split(ctx):
    g = fit._geom(ctx)
    hs = tuple(ctx.box.half_extents[a] for a in range(3))
    num = g.radius.shape[-1]
    ps = tuple(tuple(g._parts.p[a][..., f] for a in range(3)) for f in range(num))
    return hs, ps, tuple(g.radius[..., f] for f in range(num))


def _cond(ctx):
    hs, ps, rs = _split(ctx)
    thick = jnp.all(jnp.stack(hs)[:, None] >= jnp.stack([jnp.max(r) for r in rs])[None])
    return sum(jax.lax.cond(thick, fit._areas_near, fit._areas_six, hs, ps, rs))


def _six(ctx):
    return sum(fit._areas_six(*_split(ctx)))


def _array(ctx):
    return jnp.sum(fit._geom(ctx).face_areas)


VARIANTS = {"default": None, "cond": _cond, "six": _six, "array": _array}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--generations", type=int, default=2000)
    ap.add_argument("--sizes", type=int, nargs="+", default=[400, 40000, 400000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    gens = args.generations
    runs = {}
    for name, term in VARIANTS.items():
        p = GraspProblem() if term is None else GraspProblem(extra_terms={"sphere_area": term})
        s = GeneticSearch(p.fitness, p.lower, p.upper, **paper_config())
        state = s.init(jax.random.key(0), BOX)
        run = jax.jit(lambda k, st, b, s=s: s.run(k, gens, b, state=st))
        jax.block_until_ready(run(jax.random.key(1), state, BOX))

        def population(q, b, p=p):
            genomes = jnp.moveaxis(q, 0, -1)
            return jax.lax.optimization_barrier(jax.vmap(p.fitness, in_axes=(-1, None))(genomes, b))
        runs[name] = (run, state, jax.jit(population), p)
    times = {k: [] for k in runs}
    for _ in range(args.repeats):  # interleaved, so that other load hits every variant alike
        for name, (run, state, _, _) in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(run(jax.random.key(1), state, BOX))
            times[name].append(time.perf_counter() - t0)
    rows = {k: {"us_per_generation": 1e6 * min(v) / gens, "evals_per_s": {}}
            for k, v in times.items()}
    for size in args.sizes:
        p0 = runs["default"][3]
        q = jax.random.uniform(jax.random.key(0), (size, *p0.genome_shape), minval=p0.lower,
                               maxval=p0.upper)
        ref = None
        for name, (_, _, population, _) in runs.items():
            value = jax.block_until_ready(population(q, BOX))[0]
            ref = value if ref is None else ref
            assert float(jnp.max(jnp.abs(value - ref))) < 1e-4, name
            best = min(_timed(population, q) for _ in range(args.repeats))
            rows[name]["evals_per_s"][size] = size / best
    print(f"device {jax.devices()[0].device_kind}, jax {jax.__version__}; paper run {gens} "
          f"generations, min of {args.repeats}")
    header = " ".join(f"{'P=' + str(s):>11s}" for s in args.sizes)
    print(f"{'variant':10s} {'us/gen':>9s} {header}")
    for name, r in rows.items():
        print(f"{name:10s} {r['us_per_generation']:9.1f} "
              + " ".join(f"{r['evals_per_s'][s]:11.3g}" for s in args.sizes))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(machine=common.machine_info(), jax=jax.__version__,
                           generations=gens, results=rows), f, indent=1)


def _timed(fn, q):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(q, BOX))
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
