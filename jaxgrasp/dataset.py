"""``python -m jaxgrasp.dataset``: validated grasps of every object of a folder or manifest.

    python -m jaxgrasp.dataset --hand allegro.xml --objects path/to/objects/ --grasps 8 \\
        --out grasps/ [--wrist free] [--population 400] [--generations 5000] [--restarts 4]

For each object (a mesh file of the folder, or each ``file`` of a manifest's ``objects``
list, in metres), the CLI's search (:func:`jaxgrasp.config.build`: the hand, the object at
the centre of the hand's reach or searched around with ``--wrist free``) runs ``--restarts``
independent searches in one compiled call; the best ``--grasps`` distinct grasps of their
final populations are hold-tested in MuJoCo (:func:`jaxgrasp.search.candidate_grasps`) and
written, with their verdicts, to ``OUT/<object>.json`` (atomically).  ``OUT/summary.csv`` has a
row per object: candidates, held, distinct, seconds.

Seeds come from the object, not from the order of the run: object ``name`` is searched with
seed ``crc32(name) + --seed``, so a rerun, a subset, or another machine gives the same file.
An object whose file exists is skipped, so a run interrupted by Ctrl-C continues where it
stopped (the object in progress is redone).  Exit status: 0, 2 on bad input (one line),
130 when interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import zlib

from jaxgrasp.config import ConfigError

MESH_SUFFIXES = (".obj", ".stl", ".ply")
SUMMARY_FIELDS = ("object", "candidates", "held", "distinct", "best_fitness", "seconds")


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise ConfigError(message)


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m jaxgrasp.dataset",
                description="Validated grasps of every object of a folder or manifest.")
    add = p.add_argument
    add("--hand", default="salisbury", help="salisbury, shadow, or an MJCF file")
    add("--fingertips", nargs="+", metavar="NAME", help="the fingertips to use")
    add("--objects", required=True, metavar="DIR_OR_MANIFEST",
        help="a folder of OBJ/STL/PLY files or a JSON manifest with an 'objects' list")
    add("--grasps", type=int, default=8, metavar="N", help="grasps per object (default 8)")
    add("--out", required=True, metavar="DIR", help="one JSON file per object and summary.csv")
    add("--wrist", default="free", metavar="fixed|free", help="search the palm pose (default)")
    add("--scale", type=float, default=1.0, help="mesh scale factor (default 1)")
    add("--population", type=int, default=400)
    add("--generations", type=int, default=5000)
    add("--restarts", type=int, default=4, help="searches per object, run together (default 4)")
    add("--seed", type=int, default=0, help="added to each object's own seed")
    add("--candidate-distance", type=float, default=0.2,
        help="least difference between two grasps (rad / in, default 0.2)")
    add("--objective", default="paper")
    add("--processes", type=int, default=None, help="hold-test processes (default: CPU count)")
    add("--no-progress", action="store_true")
    return p


def object_files(source: str) -> list[tuple[str, str]]:
    """``(name, path)`` of every object of a folder (its mesh files, sorted) or a manifest
    (``{"objects": [{"name": ..., "file": ...}, ...]}``, files relative to it)."""
    if os.path.isdir(source):
        files = sorted(f for f in os.listdir(source) if f.lower().endswith(MESH_SUFFIXES))
        out = [(os.path.splitext(f)[0], os.path.join(source, f)) for f in files]
    elif os.path.isfile(source):
        try:
            with open(source) as f:
                entries = json.load(f)["objects"]
            base = os.path.dirname(os.path.abspath(source))
            out = [(str(e.get("name") or os.path.splitext(e["file"])[0]),
                    os.path.join(base, e["file"])) for e in entries]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"--objects {source}: not a manifest with an 'objects' list of "
                              f"files ({e})") from None
    else:
        raise ConfigError(f"--objects {source}: no such folder or manifest")
    if not out:
        raise ConfigError(f"--objects {source}: no objects (OBJ, STL or PLY files) there")
    return out


def object_seed(name: str, seed: int) -> int:
    """The search seed of object ``name``: ``crc32(name) + seed`` (mod 2^32)."""
    return (zlib.crc32(name.encode()) + seed) % 2**32


def grasp_object(args, name: str, path: str) -> dict:
    """Search, pick and hold-test the grasps of one object; the record of its file."""
    import jax

    from jaxgrasp import config, fitness
    from jaxgrasp.search import candidate_grasps, run_restarts

    cfg = config.resolve(flags=dict(
        hand=args.hand, fingertips=tuple(args.fingertips) if args.fingertips else None,
        object="mesh", mesh=path, scale=args.scale, wrist=args.wrist, objective=args.objective,
        search=dict(population=args.population, generations=args.generations,
                    seed=object_seed(name, args.seed), restarts=args.restarts,
                    candidates=args.grasps, candidate_distance=args.candidate_distance)),
        valid_weights=set(fitness.TERMS))
    problem, obj, search = config.build(cfg)
    t0 = time.perf_counter()
    key = jax.random.key(cfg.seed)
    state = (run_restarts(search, key, cfg.restarts) if cfg.restarts > 1
             else search.run(key)).state
    found = candidate_grasps(search, state, cfg.candidates, cfg.candidate_distance,
                             processes=args.processes)
    seconds = time.perf_counter() - t0
    grasps = [config.candidate_record(problem, c) for c in found]
    return {"object": name, "file": os.path.abspath(path), "hand": problem.hand.info.name,
            "seed": cfg.seed, "wrist": cfg.wrist, "unit": "inch",
            "object_record": obj.geometry().label, "grasps": grasps,
            "candidates": len(grasps), "held": sum(bool(g.get("holds")) for g in grasps),
            "seconds": seconds, "settings": cfg.to_dict()}


def _atomic_json(path: str, doc) -> None:
    with open(path + ".tmp", "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(path + ".tmp", path)


def summary_rows(out: str, names) -> list[dict]:
    """The summary row of every finished object (its file read back)."""
    rows = []
    for name in names:
        path = os.path.join(out, f"{name}.json")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            r = json.load(f)
        held = [g for g in r["grasps"] if g.get("holds")]
        rows.append({"object": name, "candidates": r["candidates"], "held": len(held),
                     "distinct": r["candidates"],
                     "best_fitness": max((g["fitness"] for g in r["grasps"]), default=None),
                     "seconds": round(r["seconds"], 2)})
    return rows


def write_summary(out: str, rows: list[dict]) -> None:
    lines = [",".join(SUMMARY_FIELDS)] + [
        ",".join("" if r[k] is None else str(r[k]) for k in SUMMARY_FIELDS) for r in rows]
    with open(os.path.join(out, "summary.csv.tmp"), "w") as f:
        f.write("\n".join(lines) + "\n")
    os.replace(os.path.join(out, "summary.csv.tmp"), os.path.join(out, "summary.csv"))


def main(argv=None) -> int:
    try:
        args = parser().parse_args(argv)
        if args.grasps < 1:
            raise ConfigError(f"--grasps must be >= 1, got {args.grasps}")
        objects = object_files(args.objects)
        os.makedirs(args.out, exist_ok=True)
        todo = [(n, p) for n, p in objects if not os.path.exists(os.path.join(args.out,
                                                                               f"{n}.json"))]
        progress = not args.no_progress and sys.stderr.isatty()
        t0, done = time.perf_counter(), len(objects) - len(todo)
        try:
            for name, path in todo:
                record = grasp_object(args, name, path)
                _atomic_json(os.path.join(args.out, f"{name}.json"), record)
                done += 1
                rows = summary_rows(args.out, [n for n, _ in objects])
                write_summary(args.out, rows)
                held = sum(r["held"] for r in rows)
                rate = held / max(time.perf_counter() - t0, 1e-9)
                line = (f"[{done}/{len(objects)}] {name}: {record['held']}/"
                        f"{record['candidates']} held ({rate:.2f} held grasps/s)")
                print(("\r" + line) if progress else line, file=sys.stderr, flush=True)
        except KeyboardInterrupt:
            print(f"\njaxgrasp.dataset: interrupted; {done}/{len(objects)} objects done in "
                  f"{args.out}; run the same command again to continue", file=sys.stderr)
            return 130
        rows = summary_rows(args.out, [n for n, _ in objects])
        write_summary(args.out, rows)
        print(f"{len(rows)} objects, {sum(r['candidates'] for r in rows)} grasps, "
              f"{sum(r['held'] for r in rows)} held; {args.out}/summary.csv")
        return 0
    except ConfigError as e:
        print(f"jaxgrasp.dataset: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
