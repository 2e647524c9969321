"""``python -m jaxgrasp.dataset``: validated grasps of every object of a folder or manifest.

    python -m jaxgrasp.dataset --hand allegro.xml --objects path/to/objects/ --grasps 8 \\
        --out grasps/ [--wrist free] [--population 400] [--generations 5000] [--restarts 4]

For each object (a mesh file of the folder, or each ``file`` of a manifest's ``objects``
list, in metres), the CLI's search (:func:`jaxgrasp.config.build`: the hand, the object at
the centre of the hand's reach or searched around with ``--wrist free``) runs ``--restarts``
independent searches in one compiled call; the best ``--grasps`` distinct grasps that touch
the object (from the archive and their final populations) are hold-tested in MuJoCo
(:func:`jaxgrasp.search.candidate_grasps`) and written, with their verdicts, to
``OUT/<object>.json`` (atomically).  ``OUT/summary.csv`` has a row per object: candidates,
held, distinct, best fitness, seconds (from ``OUT/timing.csv``; the object files hold nothing
that depends on the machine or the time).

With ``--ray [ADDRESS]`` (the ``ray`` extra) every object is a Ray task (one CPU, or
``--ray-gpus`` GPUs): on a local cluster, or on the cluster at ``ADDRESS``.  A task whose
worker dies is run again elsewhere (``--ray-retries``); the driver writes every file as its
task returns, so no object is lost or written twice, and the files are those of a
one-machine run.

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

from jaxgrasp.atomic import write_text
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
        help="least fingertip displacement between two grasps touching with the same "
        "fingers, in (default 0.2)")
    add("--objective", default="paper")
    add("--squeeze", default="depth", metavar="depth|balanced",
        help="the hold test's squeeze (default depth; docs/physics.md)")
    add("--processes", type=int, default=None, help="hold-test processes (default: CPU count)")
    add("--no-progress", action="store_true")
    add("--ray", nargs="?", const="local", metavar="ADDRESS",
        help="spread the objects over Ray tasks: a local cluster, or the cluster at ADDRESS "
        "('auto': the one this machine belongs to); needs ray")
    add("--ray-cpus", type=int, help="CPUs of a local Ray cluster (default: all)")
    add("--ray-gpus", type=float, default=0.0, help="GPUs each object's task asks Ray for")
    add("--ray-retries", type=int, default=3, help="retries of a task whose worker died")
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


def search_object(args, name: str, path: str) -> tuple:
    """The search of one object and its candidates, not yet hold-tested:
    ``(cfg, problem, obj, candidates)`` (:func:`jaxgrasp.search.candidate_grasps` with
    ``validate=False``)."""
    import jax

    from jaxgrasp import config, fitness
    from jaxgrasp.search import candidate_grasps, run_archived

    cfg = config.resolve(flags=dict(
        hand=args.hand, fingertips=tuple(args.fingertips) if args.fingertips else None,
        object="mesh", mesh=path, scale=args.scale, wrist=args.wrist, objective=args.objective,
        search=dict(population=args.population, generations=args.generations,
                    seed=object_seed(name, args.seed), restarts=args.restarts,
                    candidates=args.grasps, candidate_distance=args.candidate_distance,
                    squeeze=args.squeeze)),
        valid_weights=set(fitness.TERMS))
    problem, obj, search = config.build(cfg)
    state, archive = run_archived(search, jax.random.key(cfg.seed), cfg.chunk, cfg.candidates,
                                  cfg.candidate_distance, cfg.restarts)
    found = candidate_grasps(search, state, cfg.candidates, cfg.candidate_distance,
                             validate=False, archive=archive)
    return cfg, problem, obj, found


def object_record(name: str, path: str, cfg, problem, obj, found: list[dict]) -> dict:
    """The record of an object's file from its hold-tested candidates."""
    from jaxgrasp import config

    grasps = [config.candidate_record(problem, c) for c in found]
    return {"object": name, "file": os.path.abspath(path), "hand": problem.hand.info.name,
            "seed": cfg.seed, "wrist": cfg.wrist, "unit": "inch",
            "object_record": obj.geometry().label, "grasps": grasps,
            "candidates": len(grasps), "held": sum(bool(g.get("holds")) for g in grasps),
            "settings": cfg.to_dict()}


def grasp_object(args, name: str, path: str, pool=None) -> dict:
    """Search, pick and hold-test the grasps of one object (on ``pool``, a
    :func:`jaxgrasp.physics.validation_pool`, when given); the record of its file."""
    from jaxgrasp.physics import validate_many
    from jaxgrasp.search import hold_jobs, set_verdicts

    cfg, problem, obj, found = search_object(args, name, path)
    set_verdicts(found, validate_many(hold_jobs(problem, found), processes=args.processes,
                                      config=cfg.hold_test(), pool=pool))
    return object_record(name, path, cfg, problem, obj, found)


def _read_times(out: str) -> dict:
    path = os.path.join(out, "timing.csv")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        rows = [line.rstrip("\n").split(",") for line in f][1:]
    return {r[0]: float(r[1]) for r in rows if len(r) >= 2}


def _write_times(out: str, times: dict) -> None:
    text = "object,seconds\n" + "".join(f"{k},{v:.3f}\n" for k, v in times.items())
    write_text(os.path.join(out, "timing.csv"), text)


def summary_rows(out: str, names) -> list[dict]:
    """The summary row of every finished object (its file read back, its time from
    ``timing.csv``: the seconds its search and hold tests took, where this folder knows)."""
    times = _read_times(out)
    rows = []
    for name in names:
        path = os.path.join(out, f"{name}.json")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            r = json.load(f)
        rows.append({"object": name, "candidates": r["candidates"], "held": r["held"],
                     "distinct": r["candidates"],
                     "best_fitness": max((g["fitness"] for g in r["grasps"]), default=None),
                     "seconds": times.get(name)})
    return rows


def write_summary(out: str, rows: list[dict]) -> None:
    lines = [",".join(SUMMARY_FIELDS)] + [
        ",".join("" if r[k] is None else str(r[k]) for k in SUMMARY_FIELDS) for r in rows]
    write_text(os.path.join(out, "summary.csv"), "\n".join(lines) + "\n")


def _task(args: dict, name: str, path: str, pool=None) -> tuple[dict, float]:
    """One object's record and seconds (run here or in a Ray worker)."""
    log = os.environ.get("JAXGRASP_DATASET_TASK_LOG")
    if log:  # where a task runs, for tests that stop workers mid-task
        os.makedirs(log, exist_ok=True)
        with open(os.path.join(log, f"{name}.{os.getpid()}"), "w"):
            pass
    from jaxgrasp.config import default_cache_dir, use_compilation_cache

    use_compilation_cache(default_cache_dir())  # a worker compiles a shape once, ever
    t0 = time.perf_counter()
    record = grasp_object(argparse.Namespace(**args), name, path, pool)
    return record, time.perf_counter() - t0


def _local(args, todo):
    """The objects in turn, their hold tests on one pool of processes for the whole run.
    With a pool, an object's hold tests run on it while the next object is searched (the
    device and the CPU cores work side by side); its seconds run from the start of its
    search to its verdicts. Ctrl-C during a search still finishes and hands out the object
    whose tests are running."""
    try:
        from jaxgrasp.physics import validate_async, validation_pool
    except ModuleNotFoundError as e:
        raise ConfigError(f"the hold tests need {e.name}: pip install 'jaxgrasp[physics]'") \
            from None
    from jaxgrasp.config import default_cache_dir, use_compilation_cache
    from jaxgrasp.search import hold_jobs, set_verdicts

    n = args.processes or os.cpu_count() or 1
    if n <= 1 or not todo:
        for name, path in todo:
            yield name, _task(vars(args), name, path)
        return
    use_compilation_cache(default_cache_dir())
    with validation_pool(n) as pool:
        pending = None  # (name, path, t0, cfg, problem, obj, found, verdicts)

        def finish(p):
            name, path, t0, cfg, problem, obj, found, verdicts = p
            set_verdicts(found, verdicts.get())
            return name, (object_record(name, path, cfg, problem, obj, found),
                          time.perf_counter() - t0)

        try:
            for name, path in todo:
                t0 = time.perf_counter()
                cfg, problem, obj, found = search_object(args, name, path)
                verdicts = validate_async(hold_jobs(problem, found), pool, cfg.hold_test())
                if pending is not None:
                    yield finish(pending)
                pending = (name, path, t0, cfg, problem, obj, found, verdicts)
        except KeyboardInterrupt:
            if pending is not None:  # its tests are running: keep it
                done, pending = pending, None
                yield finish(done)
            raise
        if pending is not None:
            yield finish(pending)


def _ray(args, todo):
    """The objects as Ray tasks, each retried on another worker when its worker dies; the
    driver writes every file, so none is written twice."""
    try:
        import ray
    except ModuleNotFoundError:
        raise ConfigError("--ray needs ray: pip install 'jaxgrasp[ray]'") from None
    ray.init(address=None if args.ray == "local" else args.ray, include_dashboard=False,
             log_to_driver=False, ignore_reinit_error=True,
             **({"num_cpus": args.ray_cpus} if args.ray == "local" and args.ray_cpus else {}))
    task = ray.remote(num_cpus=1, num_gpus=args.ray_gpus, max_retries=args.ray_retries)(_task)
    settings = dict(vars(args), processes=1)  # one worker = one CPU: hold tests in-process
    pending = {task.remote(settings, name, path): name for name, path in todo}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                yield pending.pop(ref), ray.get(ref)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        ray.shutdown()


def main(argv=None) -> int:
    try:
        args = parser().parse_args(argv)
        if args.grasps < 1:
            raise ConfigError(f"--grasps must be >= 1, got {args.grasps}")
        objects = object_files(args.objects)
        names = [n for n, _ in objects]
        if len(set(names)) != len(names):
            raise ConfigError(f"--objects {args.objects}: two objects share a name")
        os.makedirs(args.out, exist_ok=True)
        todo = [(n, p) for n, p in objects
                if not os.path.exists(os.path.join(args.out, f"{n}.json"))]
        progress = not args.no_progress and sys.stderr.isatty()
        t0, done, held = time.perf_counter(), len(objects) - len(todo), 0
        times = _read_times(args.out)
        try:
            for name, (record, seconds) in (_ray if args.ray else _local)(args, todo):
                write_text(os.path.join(args.out, f"{name}.json"), json.dumps(record, indent=1))
                times[name] = seconds
                _write_times(args.out, times)
                done += 1
                held += record["held"]
                rate = held / max(time.perf_counter() - t0, 1e-9)
                line = (f"[{done}/{len(objects)}] {name}: {record['held']}/"
                        f"{record['candidates']} held; {rate:.3g} held grasps/s")
                print(("\r" + line) if progress else line, file=sys.stderr, end="" if progress
                      else "\n", flush=True)
        except KeyboardInterrupt:
            write_summary(args.out, summary_rows(args.out, names))
            print(f"\njaxgrasp.dataset: interrupted; {done}/{len(objects)} objects done in "
                  f"{args.out}; run the same command again to continue", file=sys.stderr)
            return 130
        if progress:
            print(file=sys.stderr)
        rows = summary_rows(args.out, names)
        write_summary(args.out, rows)
        print(f"{len(rows)} objects, {sum(r['candidates'] for r in rows)} grasps, "
              f"{sum(r['held'] for r in rows)} held; {args.out}/summary.csv")
        return 0
    except ConfigError as e:
        print(f"jaxgrasp.dataset: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
