"""Candidate grasps that hold: ``jaxgrasp.run --candidates K`` over many cases and seeds.

    python -m benchmarks.candidates [--hand NAME_OR_MJCF] [--objective hold]
        [--weights NAME=VALUE ...] [--model-kp KP] [--candidates 32] [--candidate-distance 0.2]
        [--wrist fixed|free] [--seeds 4] [--presets ...]
        [--random-boxes 4] [--shapes ...] [--meshes PATH ...] [--generations 5000]
        [--population 400] [--restarts 1] [--processes N] [--json FILE]
        [--squeeze-depth IN] [--pregrasp-distance IN] [--friction MU]
        [--squeeze depth|balanced] [--squeeze-force N] [--squeeze-friction MU]
    python -m benchmarks.candidates --table FILE
    python -m benchmarks.candidates --revalidate FILE [hold-test flags] --json OUT

For every case (the cases of :mod:`benchmarks.quality`: presets, random boxes, primitives,
meshes) and seed it runs ONE search as ``python -m jaxgrasp.run --candidates K`` does
(:func:`jaxgrasp.search.run_archived`: the population merged into an archive of distinct
grasps every 10 generations), takes the best ``K`` distinct candidates
(:func:`jaxgrasp.search.candidate_grasps`) and hold-tests each in MuJoCo on a process pool.
Per search it records:

* ``best holds``: the grasp the CLI reports (the highest-ranked candidate that holds) holds,
  i.e. at least one candidate holds; ``top holds``: the highest-ranked candidate holds (what
  a run without candidates would report);
* ``holding``: how many of the ``K`` candidates hold (distinct by construction: their contact
  layouts differ, :func:`jaxgrasp.candidates.layout_distance` above
  ``--candidate-distance``);
* the same two with the penetration of DexGraspBench's acceptance: a candidate counts there
  when it holds and its hand-object penetration at the grasp pose (before the squeeze) is
  under :data:`PENETRATION_MM` = 1 mm;
* times: the search (compilation excluded, measured with JAX's monitoring events), the
  compilation (the search's programs and the candidates' report program), and the hold tests
  (the candidates' reports and their MuJoCo tests, each also recorded alone: ``report_s``
  and ``mujoco_s``); ``held/s`` = holding candidates per second of search plus hold tests.

Output: a Markdown table per case and pooled (with 95 % Wilson intervals), and a JSON file of
every candidate's record (:func:`slim_record`) with the machine, versions and settings,
written after every search: ``--json FILE``, by default
``benchmarks/results/candidates[-HAND]_<device>.json``.  ``--table FILE`` recomputes the
tables of a stored run from its records (and rewrites its ``summary``, ``table_markdown``
and ``touching_markdown``: the candidates by fingertips touching) without searching.
``--revalidate FILE`` hold-tests a stored run's candidates again with the hold-test flags
given (``--model-kp``, ``--squeeze-depth``, ``--pregrasp-distance``, ``--friction``; the others
as the run had them): the same grasps, new verdicts and tables, written to ``--json OUT``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import math
import os
import sys
import time

from benchmarks import common, quality
from benchmarks.quality import (
    BOX_SEED,
    PRESET_NAMES,
    _CompileTimer,
    _config,
    _persistent_cache,
    mesh_cases,
    preset_cases,
    random_boxes,
    shape_cases,
    wilson,
)

COLUMNS = ("case", "searches", "candidates", "best holds %", "top holds %",
           "holding per search", "best holds, pen. < 1 mm %", "holding, pen. < 1 mm",
           "search s", "compile s", "hold tests s", "held/s")
#: DexGraspBench's hand-object penetration target (mm): a holding candidate whose penetration
#: at the grasp pose (before the squeeze) is below it counts in the "pen. < 1 mm" columns.
PENETRATION_MM = 1.0


def case_setup(case: dict, settings: dict) -> tuple:
    """``(cfg, problem, search)`` of ``case``: built once and searched with every seed (the
    search keeps its compiled programs, so a second seed compiles nothing)."""
    cfg = _config(settings["objective"], case, settings)
    cfg = dataclasses.replace(cfg, wrist=settings["wrist"], candidates=settings["candidates"],
                              candidate_distance=settings["candidate_distance"],
                              restarts=settings["restarts"])
    _, problem, _, search = common.grasp_setup(cfg)
    return cfg, problem, search


def run_case(case: dict, seed: int, settings: dict, pool=None, setup=None) -> dict:
    """One search of ``case`` with ``jax.random.key(seed)``, its candidates and their hold
    tests (on ``pool``, a :func:`jaxgrasp.physics.validation_pool`, when given): a record of
    the numbers above. ``setup``: the case's :func:`case_setup` (default: built here)."""
    import jax

    from jaxgrasp.config import candidate_record
    from jaxgrasp.physics import validate_many
    from jaxgrasp.search import candidate_grasps, hold_jobs, run_archived, set_verdicts

    cfg, problem, search = setup or case_setup(case, settings)
    k, dist = settings["candidates"], settings["candidate_distance"]
    with _CompileTimer() as ct:
        t = time.perf_counter()
        state, archive = run_archived(search, jax.random.key(seed), cfg.chunk, k, dist,
                                      cfg.restarts)
        wall = time.perf_counter() - t
    physics = physics_config(settings)
    with _CompileTimer() as ct_report:  # the report's program compiles at the first candidate
        t = time.perf_counter()
        found = candidate_grasps(search, state, k, dist, validate=False, archive=archive)
        report = time.perf_counter() - t
    t = time.perf_counter()
    set_verdicts(found, validate_many(hold_jobs(problem, found),
                                      processes=settings["processes"], config=physics,
                                      pool=pool))
    mujoco_s = time.perf_counter() - t
    holds = [bool(c.get("holds")) for c in found]
    return dict(case=case["name"], seed=seed, candidates=len(found), **verdicts(holds),
                search_s=max(wall - ct.total, 0.0), compile_s=ct.total + ct_report.total,
                physics_s=max(report - ct_report.total, 0.0) + mujoco_s,
                report_s=max(report - ct_report.total, 0.0), mujoco_s=mujoco_s,
                records=[slim_record(candidate_record(problem, c)) for c in found])


def verdicts(holds: list[bool]) -> dict:
    """A search's numbers of its candidates' verdicts (best first): ``holding``,
    ``best_holds`` (some candidate holds), ``top_holds`` and ``best_rank``."""
    return dict(holding=sum(holds), best_holds=any(holds), top_holds=bool(holds and holds[0]),
                best_rank=next((i for i, h in enumerate(holds) if h), None))


def slim_record(rec: dict) -> dict:
    """A candidate's record (:func:`jaxgrasp.config.candidate_record`) without what repeats
    (joints by name, the fitness components, the hold test's per-direction detail)."""
    return {**{k: v for k, v in rec.items() if k not in ("joints", "components", "physics")},
            "physics": slim_physics(rec.get("physics") or {})}


def slim_physics(phys: dict) -> dict:
    """A hold test's verdict (``ValidationResult.to_dict()``) without the per-direction
    numbers and squeeze targets; ``failed``: the directions that did not pass."""
    keep = ("success", "max_penetration_mm", "max_penetration_body", "hand_hand_penetration",
            "fingers_in_contact", "fingers_in_contact_grasp", "squeeze_displacement", "stable",
            "squeeze_kind")
    out = {k: phys[k] for k in keep if k in phys}
    if "directions" in phys:
        out["failed"] = [k for k, v in phys["directions"].items() if not v["passed"]]
    return out


#: Hold-test settings the benchmark can change: ``ValidationConfig`` field -> flag.
PHYSICS_FLAGS = {"model_kp": "--model-kp", "squeeze_depth": "--squeeze-depth",
                 "pregrasp_distance": "--pregrasp-distance", "friction": "--friction",
                 "squeeze_force": "--squeeze-force", "squeeze_friction": "--squeeze-friction"}
_MAY_BE_ZERO = ("squeeze_depth", "pregrasp_distance")


def physics_config(settings: dict):
    """The hold test's ``ValidationConfig`` of ``settings`` (its ``physics`` overrides and,
    as older runs store it, ``model_kp``); ``None`` for the defaults."""
    over = {**({"model_kp": settings["model_kp"]} if settings.get("model_kp") is not None
               else {}), **(settings.get("physics") or {})}
    if not over:
        return None
    from jaxgrasp.physics import ValidationConfig

    d = ValidationConfig()
    if "friction" in over:
        over["friction"] = (float(over["friction"]), d.friction[1])
    return d.replace(**over)


def _physics_overrides(args) -> dict:
    """The hold-test flags given (``PHYSICS_FLAGS``); ValueError on a value out of range."""
    over = {}
    for field, flag in PHYSICS_FLAGS.items():
        value = getattr(args, field)
        if value is None:
            continue
        zero_ok = field in _MAY_BE_ZERO
        if not math.isfinite(value) or value < 0 or (value == 0 and not zero_ok):
            kind = "a number >= 0" if zero_ok else "a positive number"
            raise ValueError(f"{flag} must be {kind}, got {value}")
        over[field] = value
    if args.squeeze is not None:
        over["squeeze"] = args.squeeze
    return over


def clean_holds(records: list[dict]) -> list[bool]:
    """Per candidate record: it holds with a hand-object penetration at the grasp pose below
    :data:`PENETRATION_MM`."""
    return [bool(c.get("holds")) and c["physics"].get("max_penetration_mm", math.inf)
            < PENETRATION_MM for c in records]


def summarize(runs: list[dict]) -> dict:
    n = len(runs)
    best = sum(r["best_holds"] for r in runs)
    clean = [sum(clean_holds(r["records"])) for r in runs]
    top = sum(r["top_holds"] for r in runs)
    work = sum(r["search_s"] + r["physics_s"] for r in runs)
    held = sum(r["holding"] for r in runs)
    return dict(searches=n, candidates=sum(r["candidates"] for r in runs),
                best_holds=best / n if n else float("nan"), best_holds_ci95=wilson(best, n),
                top_holds=top / n if n else float("nan"), top_holds_ci95=wilson(top, n),
                holding_mean=held / n if n else float("nan"),
                holding_min=min((r["holding"] for r in runs), default=0),
                best_holds_clean=sum(c > 0 for c in clean) / n if n else float("nan"),
                holding_clean_mean=sum(clean) / n if n else float("nan"),
                search_s=sum(r["search_s"] for r in runs) / max(n, 1),
                compile_s=sum(r["compile_s"] for r in runs),
                physics_s=sum(r["physics_s"] for r in runs) / max(n, 1),
                held_per_s=held / work if work > 0 else float("nan"))


def _row(name: str, s: dict) -> list[str]:
    ci = s["best_holds_ci95"]
    return [name, str(s["searches"]), str(s["candidates"]),
            f"{100 * s['best_holds']:.0f} (CI {100 * ci[0]:.0f}–{100 * ci[1]:.0f})",
            f"{100 * s['top_holds']:.0f}", f"{s['holding_mean']:.1f} (min {s['holding_min']})",
            f"{100 * s['best_holds_clean']:.0f}", f"{s['holding_clean_mean']:.1f}",
            f"{s['search_s']:.1f}", f"{s['compile_s']:.0f}", f"{s['physics_s']:.1f}",
            f"{s['held_per_s']:.3g}"]


def format_table(rows: list[list[str]]) -> str:
    return quality.format_table(rows, COLUMNS, text_columns=1)


def parser() -> argparse.ArgumentParser:
    from jaxgrasp.config import SQUEEZES

    p = argparse.ArgumentParser(prog="python -m benchmarks.candidates",
                                description="Hold rate of the grasp jaxgrasp.run --candidates K "
                                "reports, and distinct holding candidates per search.")
    p.add_argument("--hand", default="salisbury", help="a hand name or an MJCF file")
    p.add_argument("--objective", default="hold", help="the objective (default hold)")
    p.add_argument("--weights", nargs="+", default=[], metavar="NAME=VALUE",
                   help="override single weights of the objective (as jaxgrasp.run)")
    p.add_argument("--model-kp", type=float, default=None, metavar="KP",
                   help="the hold test's gain of a model hand's position servos, N m/rad "
                   "(default: the model's own)")
    p.add_argument("--squeeze-depth", type=float, default=None, metavar="IN",
                   help="the hold test's fingertip squeeze travel, in (default 0.2)")
    p.add_argument("--pregrasp-distance", type=float, default=None, metavar="IN",
                   help="the hold test's fingertip back-off before closing, in (default 0.25)")
    p.add_argument("--friction", type=float, default=None, metavar="MU",
                   help="the hold test's sliding friction (default 0.6)")
    p.add_argument("--squeeze", choices=SQUEEZES, default=None,
                   help="the hold test's squeeze (default depth; docs/physics.md)")
    p.add_argument("--squeeze-force", type=float, default=None, metavar="N",
                   help="the balanced squeeze's total normal force, N (default 10)")
    p.add_argument("--squeeze-friction", type=float, default=None, metavar="MU",
                   help="the friction the balanced squeeze's forces may use (default 0.5)")
    p.add_argument("--candidates", type=int, default=32, metavar="K",
                   help="candidates per search (default 32)")
    p.add_argument("--candidate-distance", type=float, default=0.2,
                   help="least fingertip displacement between candidates touching with the same "
                   "fingers, in (default 0.2)")
    p.add_argument("--wrist", choices=("fixed", "free"), default="fixed")
    p.add_argument("--presets", default=",".join(PRESET_NAMES),
                   help="comma-separated presets ('' for none; default all three)")
    p.add_argument("--random-boxes", type=int, default=4, help="random boxes (default 4)")
    p.add_argument("--box-seed", type=int, default=BOX_SEED)
    p.add_argument("--shapes", default="", help="comma-separated primitive kinds to add")
    p.add_argument("--meshes", nargs="*", default=[], metavar="PATH",
                   help="mesh files or folders (metres) to add as cases")
    p.add_argument("--seeds", type=int, default=4, help="searches per case (default 4)")
    p.add_argument("--generations", type=int, default=5000)
    p.add_argument("--population", type=int, default=400)
    p.add_argument("--restarts", type=int, default=1, help="searches per run (default 1)")
    p.add_argument("--processes", type=int, default=os.cpu_count() or 1,
                   help="hold-test pool size (default: the CPU count)")
    p.add_argument("--json", metavar="FILE", help="where to write every candidate's numbers")
    p.add_argument("--table", metavar="FILE", help="recompute the tables of a stored run "
                   "(its JSON file, rewritten with them) instead of searching")
    p.add_argument("--revalidate", metavar="FILE", help="hold-test the candidates of a stored "
                   "run again with the hold-test flags given (the same grasps, new verdicts), "
                   "instead of searching; written to --json")
    return p


def tables(cases: list[dict], runs: list[dict]) -> tuple[dict, dict, str]:
    """``(per case summaries, pooled summary, Markdown table)`` of ``runs``."""
    per_case = {c["name"]: summarize([r for r in runs if r["case"] == c["name"]])
                for c in cases if any(r["case"] == c["name"] for r in runs)}
    pooled = summarize(runs)
    rows = [_row(n, s) for n, s in per_case.items()] + [_row("**all (pooled)**", pooled)]
    return per_case, pooled, format_table(rows)


def touching_table(runs: list[dict]) -> str:
    """Markdown: the candidates by how many fingertips touch the object in the search's view
    (``touching``), with how many of them hold and the hand's fingers within the contact
    tolerance of the object in MuJoCo at the grasp pose (median)."""
    import numpy as np

    groups: dict[int, list[dict]] = {}
    for r in runs:
        for c in r["records"]:
            groups.setdefault(sum(map(bool, c["touching"])), []).append(c)
    rows = [[str(n), str(len(cs)), str(sum(c["holds"] for c in cs)),
             f"{np.median([c['physics'].get('fingers_in_contact_grasp', np.nan) for c in cs]):g}"]
            for n, cs in sorted(groups.items())]
    return quality.format_table(rows, ("fingertips touching", "candidates", "holding",
                                       "fingers in contact in MuJoCo (median)"), text_columns=0)


def retable(path: str) -> int:
    """``--table FILE``: the tables of a stored run, printed and written back into it."""
    import json

    try:
        with open(path) as f:
            doc = json.load(f)
        per_case, pooled, table = tables(doc["cases"], doc["runs"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"benchmarks.candidates: error: {path}: not a stored run ({e})", file=sys.stderr)
        return 2
    doc.update(summary=dict(per_case=per_case, pooled=pooled), table_markdown=table,
               touching_markdown=touching_table(doc["runs"]))
    common.write_json(path, doc)
    print(table + "\n\n" + doc["touching_markdown"])
    return 0


def revalidate(path: str, out: str | None, physics: dict, processes: int, argv) -> int:
    """``--revalidate FILE``: the candidates of a stored run hold-tested again, with the
    hold-test settings of ``physics`` over those the run used; the records keep their grasps
    and take the new verdicts, and the run is written to ``out`` with new tables."""
    import json

    import jax.numpy as jnp
    import numpy as np

    from jaxgrasp.physics import validate_many

    if not out:
        print("benchmarks.candidates: error: --revalidate needs --json FILE for the result",
              file=sys.stderr)
        return 2
    try:
        with open(path) as f:
            doc = json.load(f)
        settings, cases = doc["settings"], {c["name"]: c for c in doc["cases"]}
        runs = doc["runs"]
        records = [(r, c) for r in runs for c in r["records"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"benchmarks.candidates: error: {path}: not a stored run ({e})", file=sys.stderr)
        return 2
    settings = {**settings, "physics": {**(settings.get("physics") or {}),
                                        **{k: v for k, v in physics.items() if k != "model_kp"}}
                or None}
    if "model_kp" in physics:
        settings["model_kp"] = physics["model_kp"]
    t0 = time.perf_counter()
    from jaxgrasp.config import ConfigError

    problems = {}
    try:
        for name in {r["case"] for r in runs}:
            cfg = dataclasses.replace(_config(settings["objective"], cases[name], settings),
                                      wrist=settings.get("wrist", "fixed"))
            problems[name] = common.grasp_setup(cfg)[1]
    except ConfigError as e:
        print(f"benchmarks.candidates: error: {path}: {e}", file=sys.stderr)
        return 2
    jobs = []
    for r, c in records:
        problem = problems[r["case"]]
        q = jnp.asarray(c["joint_angles"], jnp.float32)
        genome = q if c.get("wrist") is None else {"joints": q, "wrist": jnp.asarray(
            [*c["wrist"]["position"], *c["wrist"]["rotvec"]], jnp.float32)}
        q, seen = problem.pose(genome)
        jobs.append((problem.hand, seen, np.asarray(q)))
    t = time.perf_counter()
    results = validate_many(jobs, processes=processes, config=physics_config(settings))
    per_test = (time.perf_counter() - t) / max(len(results), 1)
    for (_, c), res in zip(records, results, strict=True):
        c["holds"] = bool(res.success)
        c["physics"] = slim_physics(res.to_dict())
    for r in runs:
        holds = [c["holds"] for c in r["records"]]
        r.update(**verdicts(holds), physics_s=per_test * len(holds))
    per_case, pooled, table = tables(doc["cases"], runs)
    doc.update(benchmark="benchmarks.candidates --revalidate", revalidated_from=path,
               argv=list(sys.argv[1:] if argv is None else argv),
               revalidated_utc=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
               revalidate_wall_s=time.perf_counter() - t0, machine=common.machine_info(),
               versions=common.package_versions(), settings=settings,
               summary=dict(per_case=per_case, pooled=pooled), table_markdown=table,
               touching_markdown=touching_table(runs))
    common.write_json(out, doc)
    changed = ", ".join(f"{k}={v}" for k, v in physics.items()) or "the stored settings"
    print(f"jaxgrasp candidates of {path} hold-tested again ({changed}; search times as "
          f"stored, hold tests new)\n")
    print(table + "\n\n" + doc["touching_markdown"])
    print(f"wrote {out}")
    return 0


def main(argv=None) -> int:
    from jaxgrasp.config import ConfigError
    from jaxgrasp.objectives import OBJECTIVES

    args = parser().parse_args(argv)
    if args.table:
        return retable(args.table)
    if args.objective not in OBJECTIVES:
        print(f"benchmarks.candidates: error: unknown objective {args.objective!r}; "
              f"objectives: {', '.join(OBJECTIVES)}", file=sys.stderr)
        return 2
    try:
        physics = _physics_overrides(args)
    except ValueError as e:
        print(f"benchmarks.candidates: error: {e}", file=sys.stderr)
        return 2
    if args.revalidate:
        return revalidate(args.revalidate, args.json, physics, max(1, args.processes), argv)
    weights = {}
    for item in args.weights:
        name, _, value = item.partition("=")
        try:
            weights[name.strip()] = float(value)
        except ValueError:
            print(f"benchmarks.candidates: error: --weights expects NAME=NUMBER, got {item!r}",
                  file=sys.stderr)
            return 2
    for name in ("candidates", "seeds", "generations", "restarts"):
        if getattr(args, name) < 1:
            print(f"benchmarks.candidates: error: --{name} must be >= 1", file=sys.stderr)
            return 2
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    shapes = [s.strip() for s in args.shapes.split(",") if s.strip()]
    try:
        cases = (preset_cases(presets) + random_boxes(args.random_boxes, args.box_seed)
                 + shape_cases(shapes) + mesh_cases(args.meshes))
    except KeyError as e:
        print(f"benchmarks.candidates: error: unknown preset or shape {e}", file=sys.stderr)
        return 2
    if not cases:
        print("benchmarks.candidates: error: no cases", file=sys.stderr)
        return 2
    settings = dict(hand=args.hand, objective=args.objective, candidates=args.candidates,
                    candidate_distance=args.candidate_distance, wrist=args.wrist,
                    generations=args.generations, population=args.population,
                    restarts=args.restarts, processes=max(1, args.processes),
                    seeds=args.seeds, sphere_radius=None, max_penetration=None,
                    weights=weights or None, model_kp=args.model_kp,
                    physics={k: v for k, v in physics.items() if k != "model_kp"} or None)
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    info = common.machine_info()
    hand = os.path.splitext(os.path.basename(args.hand))[0]
    path = args.json or common.result_path(
        "candidates", *([] if hand == "salisbury" else [hand]))
    runs: list[dict] = []

    def write(complete: bool):  # after every search: an interrupted run keeps what it measured
        per_case, pooled, table = tables(cases, runs)
        common.write_json(path, dict(
            benchmark="benchmarks.candidates", complete=complete, started_utc=started,
            finished_utc=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            total_wall_s=time.perf_counter() - t0,
            argv=list(sys.argv[1:] if argv is None else argv), machine=info,
            versions=common.package_versions(), settings=settings, cases=cases,
            summary=dict(per_case=per_case, pooled=pooled), table_markdown=table,
            touching_markdown=touching_table(runs), runs=runs))

    try:
        # the searches of equal shapes share one compilation, the hold tests one pool of
        # processes (its start counts in the first search's hold tests)
        from jaxgrasp.physics import validation_pool

        pool = (validation_pool(settings["processes"]) if settings["processes"] > 1
                else contextlib.nullcontext())
        with _persistent_cache(), pool as pool:
            for case in cases:
                setup = case_setup(case, settings)
                for seed in range(args.seeds):
                    r = run_case(case, seed, settings, pool, setup)
                    runs.append(r)
                    write(complete=False)
                    print(f"{case['name']} seed {seed}: {r['holding']}/{r['candidates']} hold, "
                          f"search {r['search_s']:.1f} s (+{r['compile_s']:.0f} s compiling), "
                          f"hold tests {r['physics_s']:.1f} s (reports {r['report_s']:.1f} s, "
                          f"MuJoCo {r['mujoco_s']:.1f} s)", file=sys.stderr, flush=True)
    except (ConfigError, ValueError) as e:
        print(f"benchmarks.candidates: error: {e}", file=sys.stderr)
        return 2
    write(complete=True)
    print(f"jaxgrasp candidates: hand {args.hand}, objective {args.objective}"
          f"{''.join(f' {k}={v:g}' for k, v in weights.items())}, wrist "
          f"{args.wrist}, {args.candidates} candidates (distance {args.candidate_distance:g}), "
          f"population {args.population} x {args.generations} generations, restarts "
          f"{args.restarts}, {args.seeds} seeds x {len(cases)} cases\n")
    print(tables(cases, runs)[2] + "\n\n" + touching_table(runs))
    print(f"\nmachine: {info['cpu_model']} ({info['cpu_count']} CPUs), jax devices "
          f"{', '.join(info['devices'])}; {settings['processes']} hold-test processes; "
          f"total {time.perf_counter() - t0:.0f} s")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
