"""Grasp quality over many seeds: force closure, Q1 and the physics hold test.

    python -m benchmarks.quality [--objectives paper,paper+epsilon] [--seeds 16]
        [--random-boxes 16] [--generations 5000] [--population 400] [--processes N]
        [--presets long-vertical,long-horizontal,small] [--batch all|case] [--json FILE]
        [--max-penetration IN] [--sphere-radius IN] [--box-seed N] [--restarts K]
        [--hand NAME_OR_MJCF] [--shapes sphere,cylinder,capsule,ellipsoid] [--meshes PATH ...]
    python -m benchmarks.quality --quick          # 2 seeds, 2 random boxes, 60 x 60: a minute

For every objective and every case (the paper's presets, ``--random-boxes`` random boxes
drawn from the fixed numpy seed ``--box-seed``, one case per ``--shapes`` primitive and one per
``--meshes`` file) it runs ``--seeds`` independent searches and
evaluates each search's best grasp:

* feasible: every feasibility rule of the objective's :class:`~jaxgrasp.problem.GraspProblem`;
* all-touch: every virtual sphere touches the box (:func:`jaxgrasp.fitness.all_spheres_touch`);
* Q1 / force closure: :func:`jaxgrasp.metrics.epsilon_quality` and
  :func:`~jaxgrasp.metrics.force_closure` with their accurate defaults (512 directions,
  16 x 32 refinement; not the cheaper settings of the ``epsilon`` fitness term), on the
  fingertip contacts of :func:`jaxgrasp.metrics.grasp_contacts` (touching fingertips, the
  box centre as reference, torque scale = the box half-diagonal);
* physics: the MuJoCo hold test (:func:`jaxgrasp.physics.validate_many`, default
  :class:`~jaxgrasp.physics.ValidationConfig`; ``--squeeze balanced``: the balanced squeeze),
  all grasps of an objective in one pool call.

Hands: ``--hand`` (default the Salisbury hand) searches every case with that hand; any other
hand keeps each box's size and orientation and places it where the hand reaches
(:func:`jaxgrasp.placement.place_object`), as ``python -m jaxgrasp.run --hand H`` does.

Search ``s`` of a case uses ``jax.random.key(s)``, so each grasp is the one
``python -m jaxgrasp.run --preset P --objective O --seed s --generations G --population N``
finds (for a random box: with ``--size/--position/--euler`` from the JSON).

Restarts: with ``--restarts K`` (default 1) each grasp of a (case, seed) is the best of K
independent searches, the keys :func:`jaxgrasp.search.restart_keys`
``(jax.random.key(s), K)`` and the winner ranked by the objective's search fitness as the
engine ranks (feasible first; ties to the first restart,
:meth:`~jaxgrasp.evolve.GeneticSearch.best_index`): the grasp
``python -m jaxgrasp.run ... --seed s --restarts K`` reports. Only the winners are evaluated
(Q1, force closure); every restart's best grasp is hold-tested, so the table's "pick physics"
column is the success rate of ``--pick physics`` (the best restart, in the same ranking, whose
grasp holds; a grasp counts as held when any of its K restarts holds). Each grasp record adds
``restart`` (the winner), ``restart_search_fitness``, ``restart_physics_success``,
``pick_physics_restart`` and ``pick_physics_success``.

Batching: ``--batch all`` (default) runs every case, seed and restart of an objective in ONE
:func:`jaxgrasp.evolve.run_batch` call (boxes batched along axis 0, B = cases x seeds x
restarts): one compilation per objective, the best use of a GPU. ``--batch case`` makes one
call per case (B = seeds x restarts); the calls have the same shapes, and a persistent
compilation cache (a temporary directory unless JAX already has one) makes them share one
compilation. The wall time per search is ``(call wall - compile time) / B``: the amortised cost
of one search in the batch (a grasp costs ``restarts`` searches: ``wall_per_grasp_s``); the
compile time is measured with JAX's monitoring events and reported separately.

Output: a Markdown table (for benchmarks/RESULTS.md), one pooled summary line per objective,
the verdict on the target (>= 90 % physics success with the best objective) and a JSON file of
every grasp's numbers with the machine, versions and settings: ``--json FILE``, by default
``benchmarks/results/quality[-SETTING]_<device>.json`` (:func:`result_settings`: e.g.
``quality-hold_cpu.json`` for ``--objectives hold``, ``quality-hold-r4_h100.json`` with
``--restarts 4`` on an H100), overwritten by the next run in that setting.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import math
import os
import sys
import tempfile
import time

import numpy as np

from benchmarks import common

PRESET_NAMES = ("long-vertical", "long-horizontal", "small")
DEFAULT_OBJECTIVES = ("paper", "paper+epsilon")
TARGET_SUCCESS = 0.90
BOX_SEED = 20240517  # the random boxes' numpy seed (fixed: the same boxes on every machine)

QUICK = dict(seeds=2, random_boxes=2, generations=60, population=60)
FULL = dict(seeds=16, random_boxes=16, generations=5000, population=400)

# Random boxes: side lengths, centre ranges and clearance above the palm (inches).
SIZE_RANGE = (0.75, 3.0)
XY_RANGE = 0.3
Z_RANGE = (2.0, 3.5)
MIN_CLEARANCE = 0.5  # lowest point of the box above the palm plane z = 0


# --------------------------------------------------------------------------- random boxes
def random_boxes(n: int, seed: int = BOX_SEED) -> list[dict]:
    """``n`` random boxes in the middle of the Salisbury hand's reach, deterministic in ``seed``.

    Each is a dict ``name, size [3], position [3], euler [3]`` (inches, XYZ Euler degrees, the
    convention of :func:`jaxgrasp.config.euler_to_matrix`): sides uniform in 0.75-3 in, a
    uniformly random orientation (yaw, pitch, roll), centre x, y uniform in +-0.3 in and z
    uniform in the part of 2-3.5 in where the box's lowest point is >= 0.5 in above the palm.
    A draw with no such z (a large box standing on a corner) is redrawn.
    """
    from jaxgrasp.config import euler_to_matrix

    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        size = rng.uniform(*SIZE_RANGE, size=3)
        euler = rng.uniform(-180.0, 180.0, size=3)
        xy = rng.uniform(-XY_RANGE, XY_RANGE, size=2)
        u = rng.uniform()
        rot = euler_to_matrix(euler)
        extent_z = float(np.abs(rot[2]) @ (size / 2))  # half-height of the rotated box
        z_lo = max(Z_RANGE[0], MIN_CLEARANCE + extent_z)
        if z_lo > Z_RANGE[1]:
            continue
        z = z_lo + u * (Z_RANGE[1] - z_lo)
        out.append(dict(name=f"random-{len(out):02d}",
                        size=[round(float(v), 4) for v in size],
                        position=[round(float(xy[0]), 4), round(float(xy[1]), 4),
                                  round(float(z), 4)],
                        euler=[round(float(v), 3) for v in euler]))
    return out


def preset_cases(names) -> list[dict]:
    from jaxgrasp.config import PRESETS

    return [dict(name=n, size=list(PRESETS[n]["size"]), position=list(PRESETS[n]["position"]),
                 euler=list(PRESETS[n]["euler"])) for n in names]


# --------------------------------------------------------------------------- statistics
def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k / n (``(nan, nan)`` for n = 0)."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def summarize(grasps: list[dict]) -> dict:
    """Shares (0-1), mean Q1 and median wall of a list of grasp records."""
    n = len(grasps)

    def share(key):
        return sum(bool(g[key]) for g in grasps) / n if n else math.nan

    q1 = [g["q1"] for g in grasps if g["q1"] is not None]
    walls = [g["wall_per_search_s"] for g in grasps if g.get("wall_per_search_s") is not None]
    ok = sum(bool(g["physics_success"]) for g in grasps)
    out = dict(n=n, feasible=share("feasible"), all_touch=share("all_touch"),
               force_closure=share("force_closure"),
               mean_q1=float(np.mean(q1)) if q1 else math.nan,
               median_q1=float(np.median(q1)) if q1 else math.nan,
               physics_success=share("physics_success"), physics_successes=ok,
               physics_ci95=wilson(ok, n),
               median_wall_per_search_s=float(np.median(walls)) if walls else math.nan)
    if n and all("pick_physics_success" in g for g in grasps):  # restarts: --pick physics
        picked = sum(bool(g["pick_physics_success"]) for g in grasps)
        out.update(pick_physics_success=picked / n, pick_physics_successes=picked,
                   pick_physics_ci95=wilson(picked, n))
    return out


# --------------------------------------------------------------------------- formatting
COLUMNS = ("objective", "case", "n", "feasible %", "all-touch %", "force-closure %", "mean Q1",
           "physics success %", "pick physics %", "wall/search s")


def _pct(x) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f}"


def _num(x, fmt) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def table_row(objective: str, case: str, s: dict) -> list[str]:
    return [objective, case, str(s["n"]), _pct(s["feasible"]), _pct(s["all_touch"]),
            _pct(s["force_closure"]), _num(s["mean_q1"], ".4f"), _pct(s["physics_success"]),
            _pct(s.get("pick_physics_success")), _num(s["median_wall_per_search_s"], ".3g")]


def format_table(rows: list[list[str]], columns=COLUMNS, text_columns: int = 2) -> str:
    """A Markdown table (columns padded to line up in a terminal too); the first
    ``text_columns`` left-aligned, the numbers right-aligned."""
    rows = [list(columns)] + rows
    widths = [max(len(r[i]) for r in rows) for i in range(len(columns))]

    def line(r):
        cells = [c.ljust(w) if i < text_columns else c.rjust(w)
                 for i, (c, w) in enumerate(zip(r, widths))]
        return "| " + " | ".join(cells) + " |"

    sep = "|" + "|".join(("-" * (w + 1) + ":" if i >= text_columns else ":" + "-" * (w + 1))
                         for i, w in enumerate(widths)) + "|"
    return "\n".join([line(rows[0]), sep] + [line(r) for r in rows[1:]])


def summary_line(objective: str, s: dict) -> str:
    lo, hi = s["physics_ci95"]
    return (f"{objective}: {s['n']} grasps (all cases pooled): feasible {_pct(s['feasible'])} %, "
            f"all-touch {_pct(s['all_touch'])} %, force closure {_pct(s['force_closure'])} %, "
            f"mean Q1 {_num(s['mean_q1'], '.4f')}, physics success "
            f"{s['physics_successes']}/{s['n']} = {_pct(s['physics_success'])} % "
            f"(95 % CI {_pct(lo)}-{_pct(hi)} %)" + _pick_text(s))


def _pick_text(s: dict) -> str:
    if "pick_physics_success" not in s:
        return ""
    lo, hi = s["pick_physics_ci95"]
    return (f"; with --pick physics (the best restart that holds): "
            f"{s['pick_physics_successes']}/{s['n']} = {_pct(s['pick_physics_success'])} % "
            f"(95 % CI {_pct(lo)}-{_pct(hi)} %)")


def target_verdict(pooled: dict[str, dict]) -> tuple[str, dict]:
    """The target line: >= 90 % physics success with the best objective (the run's best)."""
    if not pooled:
        return "target: no objective was run", {}
    best = max(pooled, key=lambda k: (pooled[k]["physics_success"], k == "paper+epsilon"))
    s = pooled[best]
    met = s["n"] > 0 and s["physics_success"] >= TARGET_SUCCESS
    text = (f"target (>= {100 * TARGET_SUCCESS:.0f} % of the best grasps pass the physics "
            f"validation with the best objective, here {best}): "
            f"{'MET' if met else 'NOT MET'} ({_pct(s['physics_success'])} %)")
    if "paper" in pooled and best != "paper":
        text += f"; the paper's plain fitness gets {_pct(pooled['paper']['physics_success'])} %"
    if "pick_physics_success" in s:
        picked = s["pick_physics_success"]
        text += (f"; with --pick physics: {'MET' if picked >= TARGET_SUCCESS else 'NOT MET'} "
                 f"({_pct(picked)} %)")
    return text, dict(best_objective=best, threshold=TARGET_SUCCESS, met=bool(met),
                      physics_success=s["physics_success"],
                      paper_physics_success=pooled.get("paper", {}).get("physics_success"),
                      pick_physics_success=s.get("pick_physics_success"))


# --------------------------------------------------------------------------- compile timing
class _CompileTimer:
    """Time spent tracing, lowering and compiling while active: the union of the time spans of
    JAX's ``/jax/core/compile/*`` monitoring events (nested traces are counted once)."""

    def __init__(self):
        self.spans: list[tuple[float, float]] = []

    def _listen(self, event, start, end, **_):
        if event.startswith("/jax/core/compile/"):
            self.spans.append((start, end))

    @property
    def total(self) -> float:
        total, last = 0.0, -math.inf
        for a, b in sorted(self.spans):
            if b > last:
                total += b - max(a, last)
                last = b
        return total

    def __enter__(self):
        import jax.monitoring

        self.spans = []
        with contextlib.suppress(AttributeError):  # no such API: compile time reads as 0
            jax.monitoring.register_event_time_span_listener(self._listen)
        return self

    def __exit__(self, *exc):
        import jax.monitoring

        with contextlib.suppress(Exception):
            jax.monitoring.unregister_event_time_span_listener(self._listen)


@contextlib.contextmanager
def _persistent_cache():
    """A persistent compilation cache for the ``--batch case`` calls (run_batch builds a new
    ``jax.jit`` per call; with the cache, calls of equal shapes reuse one executable)."""
    import jax

    if jax.config.jax_compilation_cache_dir:
        yield
        return
    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    old = {k: getattr(jax.config, k) for k in keys}
    with tempfile.TemporaryDirectory(prefix="jaxgrasp-quality-cache-") as d:
        jax.config.update("jax_compilation_cache_dir", d)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
        try:
            yield
        finally:
            for k, v in old.items():
                jax.config.update(k, v)
            with contextlib.suppress(Exception):  # forget the (deleted) cache directory
                from jax._src import compilation_cache

                compilation_cache.reset_cache()


# --------------------------------------------------------------------------- the benchmark
def _config(objective, case, settings):
    """The CLI config of one case: a box case's size, orientation and (for the Salisbury hand)
    position, or a shape/mesh case's flags; any other hand places the object where it
    reaches."""
    from jaxgrasp.config import PRESETS

    flags = dict(case.get("flags", {}))
    if "size" in case:
        flags.update(size=tuple(case["size"]), euler=tuple(case["euler"]))
    if "position" in case and settings["hand"] == "salisbury":
        flags["position"] = tuple(case["position"])
    return common.grasp_config(
        objective=objective, hand=settings["hand"],
        preset=case["name"] if case["name"] in PRESETS else None,
        sphere_radius=settings["sphere_radius"], max_penetration=settings["max_penetration"],
        weights=settings.get("weights"),
        search=dict(generations=settings["generations"], population=settings["population"],
                    seed=0), **flags)


def shape_cases(kinds) -> list[dict]:
    """One case per primitive kind, with the dimensions of
    :data:`benchmarks.fitness_cases.OBJECT_FLAGS` (in)."""
    from benchmarks.fitness_cases import OBJECT_FLAGS

    return [dict(name=k, flags=dict(OBJECT_FLAGS[k])) for k in kinds]


def mesh_cases(paths) -> list[dict]:
    """One case per mesh file (a folder: its OBJ, STL and PLY files, sorted), in metres."""
    files = []
    for p in paths:
        if os.path.isdir(p):
            files += sorted(os.path.join(p, f) for f in os.listdir(p)
                            if f.lower().endswith((".obj", ".stl", ".ply")))
        else:
            files.append(p)
    return [dict(name=os.path.splitext(os.path.basename(f))[0], flags=dict(object="mesh", mesh=f))
            for f in files]


def _evaluator(problem):
    """jit(vmap) of the per-grasp numbers of one objective's problem: its evaluation
    (``problem.evaluate``), its literature metrics (``problem.quality``) and which fingertips
    touch."""
    import jax

    from jaxgrasp import metrics

    def one(q, box):
        ev = problem.evaluate(q, box)
        quality = problem.quality(q, box)
        _, _, active, _ = metrics.grasp_contacts(problem.context(q, box))
        return dict(fitness=ev["fitness"], feasible=ev["feasible"], rules=ev["rules"],
                    components=ev["components"], all_touch=quality["all_spheres_touch"],
                    q1=quality["epsilon"], force_closure=quality["force_closure"],
                    contacts=active)

    return jax.jit(jax.vmap(one))


def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def run_objective(objective: str, cases: list[dict], settings: dict, log) -> dict:
    """Search, evaluate and validate every case x seed of one objective."""
    import jax
    import jax.numpy as jnp

    from jaxgrasp.evolve import run_batch
    from jaxgrasp.objects import Box
    from jaxgrasp.physics import validate_many

    stack_boxes = lambda objs: jax.tree.map(lambda *xs: jnp.stack(xs), *objs)
    from jaxgrasp.search import pick_held, restart_keys

    seeds, gens, k = settings["seeds"], settings["generations"], settings["restarts"]
    cfgs = [_config(objective, c, settings) for c in cases]
    built = [common.grasp_setup(c) for c in cfgs]
    objects = [b[2] for b in built]
    if len({type(o) for o in objects}) != 1 or any(
            jax.tree.structure(o) != jax.tree.structure(objects[0])
            or any(np.shape(a) != np.shape(b) for a, b in zip(jax.tree.leaves(o),
                                                               jax.tree.leaves(objects[0])))
            for o in objects):
        raise ValueError("the cases of one run_objective call must be objects of one kind "
                         "and shape (see run_cases)")
    problem = built[0][1]
    # the search depends on objective + settings only (and on whether every box is thick)
    radius = float(np.max(np.asarray(problem.params.sphere_radius)))
    thick = (isinstance(objects[0], Box)
             and all(min(np.asarray(o.size)) / 2.0 >= radius for o in objects))
    _, problem, _, search = common.grasp_setup(cfgs[0], thick_box=thick)
    boxes = objects
    # [seeds * k]: seed-major, then the k restarts of a seed (k = 1: jax.random.key(seed))
    seed_keys = jnp.concatenate([restart_keys(jax.random.key(s), k) for s in range(seeds)])

    def call(case_boxes):
        keys = jnp.concatenate([seed_keys] * len(case_boxes))
        batch = stack_boxes([b for b in case_boxes for _ in range(seeds * k)])
        with _CompileTimer() as ct:
            t = time.perf_counter()
            res = run_batch(search, keys, batch, num_generations=gens, in_axes=0)
            jax.block_until_ready(res.best_genome)
            wall = time.perf_counter() - t
        b = len(case_boxes) * seeds * k
        # the best of each (case, seed)'s k restarts, ranked as the engine ranks
        fit = np.asarray(res.best_fitness).reshape(-1, k)
        feas = np.asarray(res.best_feasible).reshape(-1, k)
        win = np.asarray(search.best_index(fit, feas))
        rows = np.arange(win.shape[0])
        genomes = np.asarray(res.best_genome).reshape(-1, k, *res.best_genome.shape[1:])
        return (genomes[rows, win], fit[rows, win], feas[rows, win], fit, feas, genomes, win,
                wall, ct.total, b)

    calls = []
    if settings["batch"] == "all":
        log(f"[{objective}] one run_batch call: {len(cases)} cases x {seeds} seeds x {k} "
            f"restarts, population {settings['population']}, {gens} generations")
        calls.append((list(range(len(cases))), call(boxes)))
    else:  # the calls share one executable through the persistent cache (see main)
        for i, c in enumerate(cases):
            log(f"[{objective}] {c['name']}: run_batch of {seeds} seeds x {k} restarts")
            calls.append(([i], call([boxes[i]])))

    genomes, best_fit, best_feas, restart_fit, winners, call_info = [], [], [], [], [], []
    restart_feas, restart_genomes = [], []
    for idx, (g, f, feas, rfit, rfeas, rgen, win, wall, comp, b) in calls:
        genomes.append(g)
        best_fit.append(f)
        best_feas.append(feas)
        restart_fit.append(rfit)
        restart_feas.append(rfeas)
        restart_genomes.append(rgen)
        winners.append(win)
        per = max(wall - comp, 0.0) / b
        call_info.append(dict(cases=[cases[i]["name"] for i in idx], batch=b, grasps=b // k,
                              restarts=k, wall_s=wall, compile_s=comp, wall_per_search_s=per,
                              wall_per_grasp_s=per * k))
        log(f"[{objective}] run_batch B={b}: {wall:.1f} s wall, {comp:.1f} s compiling, "
            f"{per:.3g} s per search" + (f", {per * k:.3g} s per grasp" if k > 1 else ""))
    genomes = np.concatenate(genomes)
    best_fit, best_feas = np.concatenate(best_fit), np.concatenate(best_feas)
    restart_fit, winners = np.concatenate(restart_fit), np.concatenate(winners)
    restart_feas, restart_genomes = np.concatenate(restart_feas), np.concatenate(restart_genomes)
    per_search = np.concatenate([[ci["wall_per_search_s"]] * ci["grasps"] for ci in call_info])

    all_boxes = [b for b in boxes for _ in range(seeds)]
    t = time.perf_counter()
    ev = jax.device_get(_evaluator(problem)(jnp.asarray(genomes), stack_boxes(all_boxes)))
    eval_wall = time.perf_counter() - t
    log(f"[{objective}] evaluated {len(genomes)} grasps (Q1, force closure) in {eval_wall:.1f} s")

    # the hold test of every restart's best grasp (k = 1: the grasps themselves), for the
    # "pick physics" selection of jaxgrasp.run --pick physics
    t = time.perf_counter()
    from jaxgrasp.physics import ValidationConfig

    base = ValidationConfig(squeeze=settings.get("squeeze", "depth"))
    phys_all = validate_many([(problem.hand, b, q) for b, qs in zip(all_boxes, restart_genomes)
                              for q in qs], processes=settings["processes"], config=base)
    phys_wall = time.perf_counter() - t
    log(f"[{objective}] physics: {len(phys_all)} hold tests in {phys_wall:.1f} s "
        f"({settings['processes']} processes)")
    phys_all = [phys_all[i * k:(i + 1) * k] for i in range(len(genomes))]
    phys = [p[w] for p, w in zip(phys_all, winners)]
    robust = {}
    if settings.get("robustness"):  # the same grasps at other squeezes and a lower friction
        for name, cfg in robustness_configs(base).items():
            t = time.perf_counter()
            jobs = [(problem.hand, b, q) for b, q in zip(all_boxes, genomes)]
            robust[name] = validate_many(jobs,
                                         processes=settings["processes"], config=cfg)
            log(f"[{objective}] robustness {name}: {len(genomes)} hold tests in "
                f"{time.perf_counter() - t:.1f} s")

    grasps = []
    for i, (q, res) in enumerate(zip(genomes, phys)):
        ci, seed = divmod(i, seeds)
        extra = {} if k == 1 else dict(
            restart=int(winners[i]), restart_search_fitness=[_finite(v) for v in restart_fit[i]],
            wall_per_grasp_s=float(per_search[i] * k),
            restart_physics_success=[bool(r.success) for r in phys_all[i]],
            pick_physics_restart=pick_held(search, restart_fit[i], restart_feas[i],
                                           [r.success for r in phys_all[i]]),
            pick_physics_success=any(bool(r.success) for r in phys_all[i]))
        grasps.append(dict(
            objective=objective, case=cases[ci]["name"], seed=int(seed),
            joint_angles=np.asarray(q, float).tolist(),
            search_fitness=_finite(best_fit[i]), search_feasible=bool(best_feas[i]),
            fitness=_finite(ev["fitness"][i]), feasible=bool(ev["feasible"][i]),
            rules={k: bool(v[i]) for k, v in ev["rules"].items()},
            components={k: _finite(v[i]) for k, v in ev["components"].items()},
            all_touch=bool(ev["all_touch"][i]), contacts=np.asarray(ev["contacts"][i]).tolist(),
            q1=_finite(ev["q1"][i]), force_closure=bool(ev["force_closure"][i]),
            physics_success=bool(res.success), physics=res.to_dict(),
            max_penetration_mm=float(res.max_penetration) * 25.4,
            max_penetration_squeezed_mm=float(res.max_penetration_squeezed) * 25.4,
            robustness={name: bool(r[i].success) for name, r in robust.items()},
            wall_per_search_s=float(per_search[i]), **extra))
    return dict(objective=objective, weights=dict(problem.weights),
                hand=problem.hand.info.name,
                sphere_radius=np.asarray(problem.params.sphere_radius, float).tolist(),
                max_penetration=cfgs[0].max_penetration,
                grasps=grasps,
                calls=call_info, eval_wall_s=eval_wall, physics_wall_s=phys_wall)


def robustness_configs(base) -> dict:
    """The hold test's variants of ``--robustness``: half and one and a half times the default
    squeeze depth, and friction 0.4 (a ``ValidationConfig`` each)."""
    return {"squeeze 0.5x": base.replace(squeeze_depth=0.5 * base.squeeze_depth),
            "squeeze 1.5x": base.replace(squeeze_depth=1.5 * base.squeeze_depth),
            "friction 0.4": base.replace(friction=(0.4, base.friction[1]))}


def robustness_table(results: dict, cases: list[dict]) -> str:
    """Per objective and case: the hold rate at the default protocol and at each variant of
    :func:`robustness_configs`, and the median and largest hand-object penetration in the
    simulation (mm, after the squeeze)."""
    head = ["objective", "case", "n", "holds %", "squeeze 0.5x %", "squeeze 1.5x %",
            "friction 0.4 %", "median pen. mm", "max pen. mm"]
    rows = [head]
    for o, r in results.items():
        for c in [*cases, None]:
            gs = [g for g in r["grasps"] if c is None or g["case"] == c["name"]]
            if not gs or "robustness" not in gs[0] or not gs[0]["robustness"]:
                continue
            share = lambda f, gs=gs: f"{100 * sum(map(f, gs)) / len(gs):.0f}"
            pen = [g["max_penetration_squeezed_mm"] for g in gs]
            rows.append([o, "all (pooled)" if c is None else c["name"], str(len(gs)),
                         share(lambda g: g["physics_success"]),
                         *(share(lambda g, n=n: g["robustness"][n])
                           for n in ("squeeze 0.5x", "squeeze 1.5x", "friction 0.4")),
                         f"{np.median(pen):.2f}", f"{np.max(pen):.2f}"])
    return "\n".join("| " + " | ".join(r) + " |" for r in rows[:1] + [["---"] * len(head)]
                     + rows[1:]) if len(rows) > 1 else ""


def run_cases(objective: str, cases: list[dict], settings: dict, log) -> dict:
    """:func:`run_objective` over cases of several object kinds: one call per group of cases
    whose objects batch together (every box in one; each other kind, and each mesh, in its
    own), the results merged in the order of the groups."""
    groups: dict[tuple, list[dict]] = {}
    for c in cases:
        flags = c.get("flags", {})
        groups.setdefault((flags.get("object", "box"), flags.get("mesh")), []).append(c)
    merged = None
    for group in groups.values():
        r = run_objective(objective, group, settings, log)
        if merged is None:
            merged = r
            continue
        merged["grasps"] += r["grasps"]
        merged["calls"] += r["calls"]
        merged["eval_wall_s"] += r["eval_wall_s"]
        merged["physics_wall_s"] += r["physics_wall_s"]
    return merged


# --------------------------------------------------------------------------- CLI
def parser() -> argparse.ArgumentParser:
    from jaxgrasp.config import SQUEEZES

    p = argparse.ArgumentParser(prog="python -m benchmarks.quality",
                                description="Force closure, Q1 and physics success of the best "
                                "grasps over many seeds, presets and random boxes.")
    p.add_argument("--objectives", default=",".join(DEFAULT_OBJECTIVES),
                   help="comma-separated objectives (default paper,paper+epsilon)")
    p.add_argument("--presets", default=",".join(PRESET_NAMES),
                   help="comma-separated presets ('' for none; default all three)")
    p.add_argument("--hand", default="salisbury",
                   help="the hand (a name or an MJCF file; default salisbury); any other hand "
                   "places each object where it reaches, keeping its size and orientation")
    p.add_argument("--shapes", default="",
                   help="comma-separated primitive kinds to add as cases (sphere, cylinder, "
                   "capsule, ellipsoid)")
    p.add_argument("--meshes", nargs="*", default=[], metavar="PATH",
                   help="mesh files or folders of meshes (metres) to add as cases")
    p.add_argument("--seeds", type=int, help="searches per case (default 16; quick 2)")
    p.add_argument("--random-boxes", type=int, help="random boxes (default 16; quick 2)")
    p.add_argument("--box-seed", type=int, default=BOX_SEED,
                   help=f"numpy seed of the random boxes (default {BOX_SEED})")
    p.add_argument("--generations", type=int, help="generations (default 5000; quick 60)")
    p.add_argument("--population", type=int, help="population (default 400; quick 60)")
    p.add_argument("--processes", type=int, default=os.cpu_count() or 1,
                   help="physics pool size (default: the CPU count)")
    p.add_argument("--max-penetration", type=float,
                   help="largest fingertip penetration the fitness allows, in (default: "
                   "jaxgrasp's, 0.125)")
    p.add_argument("--sphere-radius", type=float,
                   help="virtual-sphere radius, in (default: jaxgrasp's, 0.375)")
    p.add_argument("--restarts", type=int, default=1, metavar="K",
                   help="each grasp is the best of K independent searches of its seed, all in "
                   "the same run_batch call (default 1)")
    p.add_argument("--batch", choices=("all", "case"), default="all",
                   help="'all': one run_batch call per objective (default); 'case': one per case")
    p.add_argument("--squeeze", choices=SQUEEZES, default="depth",
                   help="the hold test's squeeze (default depth; docs/physics.md)")
    p.add_argument("--robustness", action="store_true",
                   help="also hold-test every grasp at 0.5x and 1.5x the squeeze depth and at "
                   "friction 0.4, and report the simulated penetration")
    p.add_argument("--quick", action="store_true",
                   help="tiny settings: 2 seeds, 2 random boxes, 60 generations, population 60")
    p.add_argument("--json", metavar="FILE",
                   help="write every grasp's numbers here (default: benchmarks/results/"
                   "quality[-SETTING]_DEVICE.json, see the module docstring)")
    return p


def _settings(args) -> dict:
    base = QUICK if args.quick else FULL
    s = {k: (getattr(args, k) if getattr(args, k) is not None else v) for k, v in base.items()}
    s.update(processes=max(1, args.processes), batch=args.batch, box_seed=args.box_seed,
             hand=args.hand, robustness=bool(args.robustness), squeeze=args.squeeze,
             restarts=args.restarts,
             quick=bool(args.quick), max_penetration=args.max_penetration,
             sphere_radius=args.sphere_radius)
    return s


def main(argv=None) -> int:
    from jaxgrasp.config import PRESETS, ConfigError
    from jaxgrasp.objectives import OBJECTIVES

    args = parser().parse_args(argv)
    settings = _settings(args)
    objectives = [o.strip() for o in args.objectives.split(",") if o.strip()]
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    bad = [o for o in objectives if o not in OBJECTIVES] + [p for p in presets if p not in PRESETS]
    if bad or not objectives:
        print(f"benchmarks.quality: error: unknown objective/preset {bad or '(none given)'}; "
              f"objectives: {', '.join(OBJECTIVES)}; presets: {', '.join(PRESETS)}",
              file=sys.stderr)
        return 2
    for k in ("seeds", "generations", "population", "restarts"):
        if settings[k] < 1 or (k == "population" and settings[k] < 2):
            print(f"benchmarks.quality: error: --{k} must be positive", file=sys.stderr)
            return 2
    if settings["random_boxes"] < 0:
        print("benchmarks.quality: error: --random-boxes must be >= 0", file=sys.stderr)
        return 2
    shapes = [k.strip() for k in args.shapes.split(",") if k.strip()]
    from benchmarks.fitness_cases import OBJECT_FLAGS

    if any(k not in OBJECT_FLAGS or k == "box" for k in shapes):
        print(f"benchmarks.quality: error: unknown shape in {shapes}; shapes: "
              f"{', '.join(k for k in OBJECT_FLAGS if k != 'box')}", file=sys.stderr)
        return 2
    cases = (preset_cases(presets) + random_boxes(settings["random_boxes"], settings["box_seed"])
             + shape_cases(shapes) + mesh_cases(args.meshes))
    if not cases:
        print("benchmarks.quality: error: no cases (no presets and no random boxes)",
              file=sys.stderr)
        return 2

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    results = {}
    cache = _persistent_cache() if settings["batch"] == "case" else contextlib.nullcontext()
    try:
        with cache:
            for o in objectives:
                results[o] = run_cases(o, cases, settings, log)
    except (ConfigError, ValueError) as e:
        print(f"benchmarks.quality: error: {e}", file=sys.stderr)
        return 2

    rows, per_case, pooled = [], {}, {}
    for o, r in results.items():
        per_case[o] = {}
        for c in cases:
            s = summarize([g for g in r["grasps"] if g["case"] == c["name"]])
            per_case[o][c["name"]] = s
            rows.append(table_row(o, c["name"], s))
        pooled[o] = summarize(r["grasps"])
        rows.append(table_row(o, "**all (pooled)**", pooled[o]))
    verdict, target = target_verdict(pooled)
    total = time.perf_counter() - t0
    head = (f"jaxgrasp quality: {settings['seeds']} seeds x {len(cases)} cases "
            f"({len(presets)} presets, {settings['random_boxes']} random boxes), population "
            f"{settings['population']}, {settings['generations']} generations, "
            f"restarts {settings['restarts']}, batch={settings['batch']}"
            f"{', QUICK' if settings['quick'] else ''}"
            + "".join(f", {k} {settings[k]:g} in" for k in ("max_penetration", "sphere_radius")
                      if settings[k] is not None))
    print(head)
    print()
    print(format_table(rows))
    print()
    for o in results:
        print(summary_line(o, pooled[o]))
    print(verdict)
    robust = robustness_table(results, cases)
    if robust:
        print()
        print(robust)
    info = common.machine_info()
    print(f"machine: {info['cpu_model']} ({info['cpu_count']} CPUs), jax devices "
          f"{', '.join(info['devices'])}; total {total:.0f} s")

    path = args.json or common.result_path("quality", *result_settings(objectives, settings))
    if path:
        doc = dict(
            benchmark="benchmarks.quality", started_utc=started,
            finished_utc=datetime.datetime.now(datetime.UTC).isoformat(
                timespec="seconds"),
            total_wall_s=total, argv=list(sys.argv[1:] if argv is None else argv),
            machine=info, versions=common.package_versions(), settings=settings,
            objectives=objectives,
            cases=cases, target=target, summary=dict(per_case=per_case, pooled=pooled),
            table_markdown=format_table(rows), robustness_markdown=robust,
            runs={o: {k: v for k, v in r.items() if k != "grasps"} for o, r in results.items()},
            grasps=[g for r in results.values() for g in r["grasps"]])
        common.write_json(path, doc)
        print(f"wrote {path}")
    return 0


def result_settings(objectives: list[str], settings: dict) -> list[str]:
    """The setting part of the default result file's name: the hand unless it is the Salisbury
    hand, the objectives unless they are the default ones, ``r<K>`` for ``K > 1`` restarts,
    ``squeeze-balanced`` for ``--squeeze balanced``, ``quick`` for ``--quick``."""
    hand = os.path.splitext(os.path.basename(settings.get("hand", "salisbury")))[0]
    out = [] if hand == "salisbury" else [hand]
    out += [] if tuple(objectives) == DEFAULT_OBJECTIVES else list(objectives)
    if settings["restarts"] > 1:
        out.append(f"r{settings['restarts']}")
    if settings.get("squeeze", "depth") != "depth":
        out.append(f"squeeze-{settings['squeeze']}")
    if settings["quick"]:
        out.append("quick")
    return out


if __name__ == "__main__":
    sys.exit(main())
