"""Throughput of the data-set command: objects and validated holding grasps per second, on one
process and on a local Ray cluster of 1 and 2 workers, side by side in one run.

    python -m benchmarks.dataset_throughput --objects DIR [--hand H] [--grasps 8]
        [--population 400] [--generations 5000] [--restarts 4] [--objective paper]
        [--workers 0 1 2] [--warm] [--json FILE]

Each setting runs ``python -m jaxgrasp.dataset`` on the same objects into a fresh folder
(``--workers 0``: the one-machine loop in this process; ``N > 0``: ``--ray --ray-cpus N``) and
reports the wall time, objects per second, grasps (candidates) per second and validated
holding grasps per second, with the compile-once cost included: each setting starts from a
fresh, empty persistent compilation cache (``JAXGRASP_CACHE_DIR``), so every setting pays for
compiling each object's programs once, as a first data set on a new machine does.  ``--warm``
adds the one-process setting again with the cache the first setting filled: the same data set
with (almost) no compiling, so the difference is the compile time.  For
comparison: BODex (Chen et al., "BODex: Scalable and Efficient Robotic Dexterous Grasp
Synthesis Using Bilevel Optimization", ICRA 2025) reports about 50 grasps/s on one RTX 3090
before its simulation filter and over 75 % simulation success.

Results: ``benchmarks/results/dataset-throughput_<device>.json`` (``--json`` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

from benchmarks import common

BODEX_GRASPS_PER_S = 49.8  # one RTX 3090, before the simulation filter (the BODex paper)


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.dataset_throughput",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", required=True, help="a folder of meshes or a manifest")
    p.add_argument("--hand", default="salisbury")
    p.add_argument("--grasps", type=int, default=8)
    p.add_argument("--population", type=int, default=400)
    p.add_argument("--generations", type=int, default=5000)
    p.add_argument("--restarts", type=int, default=4)
    p.add_argument("--wrist", default="free")
    p.add_argument("--objective", default="paper", help="the search's objective (paper, hold, ...)")
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2],
                   help="0: one process; N: a local Ray cluster of N CPUs")
    p.add_argument("--warm", action="store_true",
                   help="also rerun the first setting in one process with its filled cache")
    p.add_argument("--json", metavar="FILE")
    return p.parse_args(argv)


def run_setting(args, workers: int, out: str) -> dict:
    from jaxgrasp import dataset

    argv = ["--objects", args.objects, "--out", out, "--hand", args.hand, "--grasps",
            str(args.grasps), "--population", str(args.population), "--generations",
            str(args.generations), "--restarts", str(args.restarts), "--wrist", args.wrist,
            "--objective", args.objective, "--no-progress"]
    if workers:
        argv += ["--ray", "--ray-cpus", str(workers)]
    t0 = time.perf_counter()
    code = dataset.main(argv)
    wall = time.perf_counter() - t0
    files = [f for f in os.listdir(out) if f.endswith(".json")]
    records = [json.load(open(os.path.join(out, f))) for f in files]
    grasps = sum(r["candidates"] for r in records)
    held = sum(r["held"] for r in records)
    return {"workers": workers, "mode": "ray" if workers else "one process", "exit": code,
            "objects": len(records), "grasps": grasps, "held": held, "wall_s": wall,
            "objects_per_s": len(records) / wall, "grasps_per_s": grasps / wall,
            "held_grasps_per_s": held / wall, "hold_rate": held / grasps if grasps else None}


def main(argv=None) -> dict:
    args = parse_args(argv)
    path = args.json or common.result_path("dataset-throughput")
    rows = []
    result = {"benchmark": "dataset-throughput", "settings": vars(args), "rows": rows,
              "bodex_grasps_per_s": BODEX_GRASPS_PER_S}
    with tempfile.TemporaryDirectory(prefix="jaxgrasp-dataset-bench-") as tmp:
        print(f"{'mode':<14} {'workers':>7} {'objects':>7} {'grasps':>6} {'held':>5} "
              f"{'wall s':>8} {'objects/s':>9} {'held grasps/s':>13}")
        settings = [(w, f"xla-{w}", f"out-{w}") for w in args.workers]
        if args.warm:
            settings.append((0, settings[0][1], "out-warm"))
        for w, cache, out in settings:
            os.environ["JAXGRASP_CACHE_DIR"] = os.path.join(tmp, cache)  # Ray workers too
            row = run_setting(args, w, os.path.join(tmp, out))
            if out == "out-warm":
                row["mode"] = "warm cache"
            rows.append(row)
            print(f"{row['mode']:<14} {w:>7} {row['objects']:>7} {row['grasps']:>6} "
                  f"{row['held']:>5} {row['wall_s']:8.1f} {row['objects_per_s']:9.4f} "
                  f"{row['held_grasps_per_s']:13.4f}", flush=True)
            common.write_json(path, result)  # the settings done so far survive a cut run
    print(f"BODex (published): {BODEX_GRASPS_PER_S} grasps/s on one RTX 3090 before its "
          "simulation filter, > 75 % simulation success")
    return common.finish(result, path)


if __name__ == "__main__":
    main()
