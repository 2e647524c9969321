"""Run settings of the CLI: defaults, the paper's presets, TOML files and validation.

Precedence, lowest first: built-in defaults < preset < TOML file (``--config``) < command-line
flags. Every value is validated here, so a bad setting fails with one clear ``ConfigError`` line
before anything is compiled. Units: inches and degrees (``euler``) at this boundary.
:func:`build` makes the problem and the search of a config, :func:`result_record` the record
of its run; :func:`use_compilation_cache` sets up JAX's persistent compilation cache.

TOML layout (every key optional; unknown keys are errors)::

    preset = "long-vertical"
    hand = "salisbury"
    objective = "paper"            # base weights: a name of jaxgrasp.objectives.OBJECTIVES
    [object]
    size = [1.0, 1.0, 6.0]         # full side lengths, in
    position = [0.0, 0.0, 3.75]    # box centre, hand frame, in
    euler = [0.0, 0.0, 0.0]        # XYZ Euler angles, degrees (hand-from-object)
    [fitness]
    sphere_radius = 0.375          # in
    max_penetration = 0.05         # in
    [weights]                      # overrides single weights of the objective
    sphere_area = 1.0
    [search]
    population = 400
    generations = 5000
    seed = 0
    restarts = 1                   # independent searches; the best one is reported
    pick = "fitness"               # or "physics": the best restart that holds in MuJoCo
    squeeze = "depth"              # the hold test's squeeze, or "balanced"
    ...                            # every key of SEARCH_KEYS
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Mapping
from typing import Any

import numpy as np

from jaxgrasp.evolve import SearchConfig
from jaxgrasp.objectives import OBJECTIVES

__all__ = ["ConfigError", "PRESETS", "RunConfig", "SEARCH_KEYS", "build", "default_cache_dir",
           "euler_to_matrix", "load_toml", "resolve", "result_record", "use_compilation_cache",
           "validate"]


class ConfigError(ValueError):
    """A setting is missing, malformed or out of range (one line, shown to the user as is)."""


#: The keys of the ``[search]`` table (TOML, run_config.json, result.json), in their order:
#: ``population`` is ``SearchConfig.population_size``, the GA keys are SearchConfig fields,
#: the others the run's (:class:`RunConfig`).
SEARCH_KEYS = ("population", "generations", "seed", "num_elites", "tournament_size",
               "crossover", "crossover_rate", "crossover_groups", "mutation", "mutation_rate",
               "mutation_scale", "mutation_scale_final", "bounds", "chunk", "restarts", "pick",
               "candidates", "candidate_distance", "squeeze")
_GA_KEYS = ("num_elites", "tournament_size", "crossover", "crossover_rate", "crossover_groups",
            "mutation", "mutation_rate", "mutation_scale", "bounds")
#: The hold test's squeezes (``physics.SQUEEZES``, here without importing mujoco).
SQUEEZES = ("depth", "balanced")
_RUN_KEYS = ("generations", "seed", "mutation_scale_final", "chunk", "restarts", "pick",
             "candidates", "candidate_distance", "squeeze")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One CLI run: the object, the fitness, the GA settings (``search``) and the run's."""

    preset: str = "long-vertical"
    hand: str = "salisbury"  # a name of jaxgrasp.hands.HANDS or an MJCF file
    fingertips: tuple | None = None  # the fingertips searched (model names); None: every finger
    object: str = "box"  # one of OBJECT_KINDS
    size: tuple = (1.0, 1.0, 6.0)  # box: full side lengths; ellipsoid: full axis lengths, in
    radius: float | None = None  # sphere, cylinder, capsule, in
    height: float | None = None  # cylinder, capsule: length of the straight part, in
    mesh: str | None = None  # mesh file (OBJ, STL, PLY; metres)
    scale: float = 1.0  # mesh scale factor
    # the object's centre (a mesh: its bounding-box centre), hand frame, in; None: placed
    # where the hand reaches (jaxgrasp.placement.place_object)
    position: tuple | None = (0.0, 0.0, 3.75)
    euler: tuple = (0.0, 0.0, 0.0)
    # None: each fingertip's own radius (a touching sphere is a touching finger)
    sphere_radius: float | None = None
    max_penetration: float = 0.05
    objective: str = "paper"  # the base weights: one of OBJECTIVES
    weights: Mapping[str, float] | None = None  # overrides of single weights, name -> value
    # the paper's GA settings; a mutation rate of 1/9 = one gene of the Salisbury hand's nine
    search: SearchConfig = SearchConfig(mutation_rate=1.0 / 9.0)
    generations: int = 5000
    seed: int = 0
    mutation_scale_final: float = 0.01  # the mutation scale at the last generation
    chunk: int = 250  # generations per compiled chunk (progress, checkpoints); no effect on results
    restarts: int = 1  # independent searches (one batched call); the best one is reported
    # which restart is reported: "fitness" (the engine's best) or "physics" (the best one, in
    # the engine's ranking, that passes the MuJoCo hold test; needs restarts > 1)
    pick: str = "fitness"
    wrist: str = "fixed"  # "fixed" (the object's given pose in the hand) or "free" (searched)
    # K > 0: the best K distinct grasps of the final population(s), each hold-tested; the
    # reported grasp is the best one that holds
    candidates: int = 0
    candidate_distance: float = 0.2  # in: a touching fingertip moved (candidates.layout_distance)
    # the hold test's squeeze (physics.ValidationConfig.squeeze) for --pick physics,
    # --candidates and --validate: "depth" or "balanced"
    squeeze: str = "depth"

    def hold_test(self):
        """The :class:`~jaxgrasp.physics.ValidationConfig` of this run's hold tests."""
        from jaxgrasp.physics import ValidationConfig

        return ValidationConfig(squeeze=self.squeeze)

    def search_table(self) -> dict:
        """The ``[search]`` table (:data:`SEARCH_KEYS`). ``restarts`` only when > 1,
        ``pick`` only when not "fitness" and ``squeeze`` only when not "depth", so that a
        single-search run writes (result.json, run_config.json) what versions without them
        wrote."""
        d = {k: getattr(self, k) if k in _RUN_KEYS else
             getattr(self.search, "population_size" if k == "population" else k)
             for k in SEARCH_KEYS}
        if d["restarts"] == 1:
            del d["restarts"]
        if d["pick"] == "fitness":
            del d["pick"]
        if d["candidates"] == 0:
            del d["candidates"], d["candidate_distance"]
        if d["squeeze"] == "depth":
            del d["squeeze"]
        return d

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
             if f.name not in ("search",) + _RUN_KEYS}
        d.update(size=list(self.size), euler=list(self.euler),
                 position=None if self.position is None else list(self.position),
                 fingertips=None if self.fingertips is None else list(self.fingertips),
                 weights=None if self.weights is None else dict(self.weights),
                 search=self.search_table())
        return d

    @staticmethod
    def from_dict(d: Mapping) -> RunConfig:
        d = dict(d)
        table = dict(d.pop("search", {}))
        unknown = set(table) - set(SEARCH_KEYS)
        if unknown:
            raise ConfigError(f"unknown search setting {sorted(unknown)[0]!r}")
        for k in ("size", "position", "euler", "fingertips"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        ga = {k: table[k] for k in _GA_KEYS if k in table}
        if "population" in table:
            ga["population_size"] = table["population"]
        search = dataclasses.replace(RunConfig.search, **ga)
        return RunConfig(**d, search=search, **{k: table[k] for k in _RUN_KEYS if k in table})

    def rotation(self) -> np.ndarray:
        """Hand-from-object rotation of ``euler`` (extrinsic X, then Y, then Z; degrees)."""
        return euler_to_matrix(self.euler)


def euler_to_matrix(euler_deg) -> np.ndarray:
    """``[3, 3]`` rotation of XYZ Euler angles (extrinsic X, then Y, then Z; degrees)."""
    rx, ry, rz = np.deg2rad(np.asarray(euler_deg, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return z @ y @ x


# The paper's three examples (section 7). Placements put the object in the middle of the
# fingers' reach (about 3.4 in from each finger base; the bases are 2 in apart along x).
PRESETS: dict[str, dict[str, Any]] = {
    # Example 1: a long object standing along the palm normal, like a pen held upright.
    "long-vertical": dict(size=(1.0, 1.0, 6.0), position=(0.0, 0.0, 3.75), euler=(0, 0, 0)),
    # Example 2: the same object lying across the fingers (long axis along y, the axis on
    # which fingers 1 and 2 sit side by side).
    "long-horizontal": dict(size=(1.0, 6.0, 1.0), position=(0.0, 0.0, 2.5), euler=(0, 0, 0)),
    # Example 3: a small object (a 1-in cube), for the raccoon-style fingertip grasp.
    "small": dict(size=(1.0, 1.0, 1.0), position=(0.0, 0.0, 2.75), euler=(0, 0, 0)),
}


#: The object kinds of ``--object`` and their dimension settings.
OBJECT_KINDS: dict[str, tuple[str, ...]] = {
    "box": ("size",), "sphere": ("radius",), "cylinder": ("radius", "height"),
    "capsule": ("radius", "height"), "ellipsoid": ("size",), "mesh": ("mesh", "scale"),
}


def make_hand(cfg: RunConfig):
    """The :class:`~jaxgrasp.hands.Hand` of ``cfg.hand`` (a name or an MJCF file) with
    ``cfg.fingertips``; ConfigError on any problem with the model."""
    from jaxgrasp.hands import get_hand

    try:
        return get_hand(cfg.hand, fingertips=cfg.fingertips)
    except (ValueError, OSError) as e:
        raise ConfigError(str(e)) from None


def make_object(cfg: RunConfig, hand=None):
    """The object of ``cfg`` (kind, dimensions, pose; a mesh centred on its bounding box);
    without a position it is placed where ``hand`` reaches
    (:func:`jaxgrasp.placement.place_object`). ConfigError on bad input."""
    from jaxgrasp.object_kinds import make_object as factory
    from jaxgrasp.placement import place_object

    dims = {"box": dict(size=cfg.size), "ellipsoid": dict(radii=tuple(v / 2 for v in cfg.size)),
            "sphere": dict(radius=cfg.radius),
            "cylinder": dict(radius=cfg.radius, height=cfg.height),
            "capsule": dict(radius=cfg.radius, height=cfg.height),
            "mesh": dict(mesh=cfg.mesh, scale=cfg.scale)}[cfg.object]
    if cfg.object == "mesh" and hand is not None:
        # the mesh's tables serve the run's largest virtual sphere
        from jaxgrasp.meshes import MAX_RADIUS

        largest = float(np.max(np.asarray(fitness_params(cfg, hand).sphere_radius)))
        dims["max_radius"] = max(MAX_RADIUS, largest)
    rotation = cfg.rotation()
    try:
        obj = factory(cfg.object, **dims, rotation=rotation)
        verts = np.asarray(obj.geometry().vertices, np.float64)
        # the object's centre: a primitive's origin, a mesh's bounding-box centre
        centre = ((verts.min(axis=0) + verts.max(axis=0)) / 2 if cfg.object == "mesh"
                  else np.zeros(3))
        if cfg.position is not None:
            target = np.asarray(cfg.position, np.float64)
        else:
            # clear of the palm by a link radius, so the links at the palm stay out of it
            from jaxgrasp.hands import link_radii

            target = place_object(hand, verts - centre,
                                  clearance=float(np.max(np.asarray(link_radii(hand)))))
        position = tuple(float(v) for v in target - centre)
        if cfg.object == "mesh":  # moved, not rebuilt: its tables take seconds to build
            return obj.posed(position, rotation)
        return factory(cfg.object, **dims, rotation=rotation, position=position)
    except (ValueError, OSError) as e:
        raise ConfigError(str(e).rstrip(".")) from None


def fitness_params(cfg: RunConfig, hand):
    """The :class:`~jaxgrasp.fitness.FitnessParams` of ``cfg``: its sphere radius (default each
    fingertip's radius: one number when they are all equal) and penetration limit, in."""
    import jax.numpy as jnp

    from jaxgrasp.fitness import FitnessParams
    from jaxgrasp.hands import fingertip_radii

    if cfg.sphere_radius is not None:
        radius = jnp.float32(cfg.sphere_radius)
    else:
        tips = np.asarray(fingertip_radii(hand), np.float32)
        radius = jnp.float32(tips[0]) if np.all(tips == tips[0]) else jnp.asarray(tips)
    return FitnessParams(sphere_radius=radius, max_penetration=jnp.float32(cfg.max_penetration))


def build(cfg: RunConfig, thick_box: bool | None = None):
    """``(problem, obj, search)`` of a validated config: the
    :class:`~jaxgrasp.problem.GraspProblem` of its hand, object, objective and weights, the
    object, and ``problem.search`` with its GA settings (a :class:`~jaxgrasp.search.GraspSearch`).

    ``thick_box``: see :meth:`GraspProblem.search <jaxgrasp.problem.GraspProblem.search>`
    (default: whether the config's box is thick); pass False to search thinner boxes with the
    same ``search``.
    """
    from jaxgrasp.problem import GraspProblem

    hand = make_hand(cfg)
    obj = make_object(cfg, hand)
    try:
        problem = GraspProblem(hand, obj, objective=cfg.objective, weights=cfg.weights,
                               params=fitness_params(cfg, hand), wrist=cfg.wrist)
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None
    search = problem.search(cfg.generations, config=cfg.search,
                            mutation_scale_final=cfg.mutation_scale_final, thick_box=thick_box)
    return problem, obj, search


def result_record(cfg: RunConfig, problem, search, state, history, wall: float,
                  restarts=None, held=None, candidates=None) -> dict:
    """The record of a run (the CLI's result.json): ``problem.report`` of the best grasp in
    ``state`` (one search) and the run's settings.

    ``restarts``: for ``restarts`` K > 1, the batched state of all K searches (``state`` and
    ``history`` are then the winner's); adds ``restarts``, ``best_restart`` and the
    per-restart best fitness, and counts every restart's evaluations. ``held``: the
    :func:`~jaxgrasp.search.physics_pick` verdicts of ``--pick physics`` (``[K]`` bool).
    ``candidates``: :func:`~jaxgrasp.search.candidate_grasps` of ``--candidates K``; the record
    then reports the best one that holds (the best one when none holds; the search's best when
    the list is empty: no grasp touches) and lists them all.
    """
    import jax
    import numpy as np

    import jaxgrasp
    from jaxgrasp.hands import fingertip_radii, joint_mapping
    from jaxgrasp.object_kinds import describe_object
    from jaxgrasp.search import best_restart, pick_held
    from jaxgrasp.units import METRES_PER_INCH

    if candidates:
        chosen = next((c for c in candidates if c.get("holds")), candidates[0])
        q, r = chosen["genome"], chosen["report"]
    else:
        q = search.genome(state.best_genome)
        r = problem.report(q)
    joints_q, seen = problem.pose(q)
    seen = seen.geometry()  # its pose in the hand frame
    hand, info = problem.hand, problem.hand.info
    evaluations = int(state.evaluations if restarts is None else np.sum(restarts.evaluations))
    tips = np.asarray(r["fingertips"], float)
    radii = np.asarray(fingertip_radii(hand), float)
    names = list(info.fingertip_names) or [f"fingertip{i}" for i in range(len(tips))]
    obj = describe_object(problem.obj)
    obj.update(obj.pop("dimensions", {}))  # size, radius, ... beside type, as for a box
    result = {
        "jaxgrasp_version": jaxgrasp.__version__, "jax_version": jax.__version__,
        "device": str(jax.devices()[0].device_kind), "preset": cfg.preset,
        "unit": "inch", "angle_unit": "rad",
        "hand": {"name": info.name, "spec": cfg.hand, "model_file": info.model_path,
                 "root_body": info.root_body, "fingertips": names,
                 "fingertip_selection": None if cfg.fingertips is None else list(cfg.fingertips)},
        "joint_angles": r["joint_angles"], "joints": joint_mapping(hand, joints_q),
        "fingertips": {n: p.tolist() for n, p in zip(names, tips)},
        "distal_directions": r["distal_directions"],
        "fingertip_radius": float(radii[0]) if np.all(radii == radii[0]) else radii.tolist(),
        "sphere_radius": np.asarray(problem.params.sphere_radius, float).tolist(),
        "max_penetration": cfg.max_penetration,
        "object": dict(obj, euler_deg=list(cfg.euler)),
        # the object's pose in the frame of the hand's root body, in the model's unit (metres),
        # so that the grasp can be set up in MuJoCo from the model file alone
        "object_in_root_body": {"body": info.root_body, "unit": "m",
                                "position": (np.asarray(seen.position, float)
                                             * METRES_PER_INCH).tolist(),
                                "rotation": np.asarray(seen.rotation, float).tolist()},
        **{k: r[k] for k in ("fitness", "components", "weights")},
        "feasible": r["feasible"] and bool(state.best_feasible),
        "rules": r["rules"], "quality": r["quality"],
        "population": cfg.search.population_size, "generations": int(state.generation),
        "seed": cfg.seed, "search": cfg.search_table(), "objective": cfg.objective,
        "evaluations": evaluations, "wall_time_s": wall,
        "evaluations_per_s": evaluations / wall if wall > 0 else None,
        "history_final": {k: (v[-1] if v else None) for k, v in history.items()},
    }
    if "wrist" in r:
        result.update(wrist=r["wrist"], object_in_hand=r["object_in_hand"])
    if candidates is not None:
        result["candidates"] = [candidate_record(problem, c) for c in candidates]
        result["best_candidate"] = next((c["rank"] for c in candidates if c.get("holds")),
                                        0 if candidates else None)
        result["candidates_holding"] = sum(bool(c.get("holds")) for c in candidates)
    if restarts is not None:
        fit = np.asarray(restarts.best_fitness, float)
        result.update(
            restarts=int(fit.shape[0]), best_restart=best_restart(search, restarts),
            restart_best_fitness=[float(v) if np.isfinite(v) else None for v in fit],
            restart_best_feasible=np.asarray(restarts.best_feasible, bool).tolist())
    if held is not None:
        result.update(pick="physics", best_restart=pick_held(search, restarts.best_fitness,
                                                             restarts.best_feasible, held),
                      restart_physics_success=list(held))
    return result


def candidate_record(problem, candidate: dict) -> dict:
    """One entry of result.json's ``candidates``: rank, joints, wrist, the contact layout
    (``touching`` per finger, ``fingertips_in_object`` [F][3] in the object's frame, in),
    fitness, components, Q1 and the hold test's verdict of a
    :func:`~jaxgrasp.search.candidate_grasps` grasp."""
    from jaxgrasp.hands import joint_mapping

    r = candidate["report"]
    q, _ = problem.pose(candidate["genome"])
    layout = np.asarray(candidate["layout"], np.float64)
    out = {"rank": candidate["rank"], "joint_angles": r["joint_angles"],
           "joints": joint_mapping(problem.hand, q), "wrist": r.get("wrist"),
           "touching": (layout[:, 0] > 0.5).tolist(),
           "fingertips_in_object": layout[:, 1:].tolist(),
           "fitness": r["fitness"], "feasible": r["feasible"], "components": r["components"],
           "q1": r["quality"]["epsilon"], "force_closure": r["quality"]["force_closure"]}
    if "physics" in candidate:
        out.update(holds=candidate["holds"], physics=candidate["physics"])
    return out


def default_cache_dir() -> str:
    """``$JAXGRASP_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxgrasp/xla`` (``~/.cache/...``)."""
    if os.environ.get("JAXGRASP_CACHE_DIR"):
        return os.environ["JAXGRASP_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxgrasp", "xla")


def use_compilation_cache(directory: str | None) -> str | None:
    """Point JAX's persistent compilation cache at ``directory`` (``None``: leave it off) unless
    one is configured already (``JAX_COMPILATION_CACHE_DIR``); returns the directory in use.

    JAX keys each entry by the program, the compiler options and the jax/XLA versions, and
    caches only programs that took at least a second to compile; nothing is deleted (JAX's
    size cap needs the ``filelock`` package). A directory that cannot be made leaves it off."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current or directory is None:
        return current or None
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", directory)
    return directory


def _number(name, value, *, positive=False, nonneg=False, integer=False, low=None, high=None):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if integer and (not float(value).is_integer()):
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"{name} must be > 0, got {value!r}")
    if nonneg and value < 0:
        raise ConfigError(f"{name} must be >= 0, got {value!r}")
    if low is not None and value < low:
        raise ConfigError(f"{name} must be >= {low}, got {value!r}")
    if high is not None and value > high:
        raise ConfigError(f"{name} must be <= {high}, got {value!r}")
    return int(value) if integer else float(value)


def _triple(name, value, **kw):
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ConfigError(f"{name} must be three numbers, got {value!r}")
    return tuple(_number(f"{name}[{i}]", v, **kw) for i, v in enumerate(value))


def _choice(name, value, options):
    if value not in options:
        raise ConfigError(f"{name} must be one of {', '.join(options)}; got {value!r}")
    return value


def validate(cfg: RunConfig, valid_weights=None) -> RunConfig:
    """Check every field; returns the config with numbers normalised. Raises ConfigError."""
    from jaxgrasp.hands import HANDS

    _choice("preset", cfg.preset, list(PRESETS))
    _choice("objective", cfg.objective, list(OBJECTIVES))
    _choice("wrist", cfg.wrist, ["fixed", "free"])
    if not isinstance(cfg.hand, str) or not (cfg.hand in HANDS or cfg.hand.endswith(".xml")):
        raise ConfigError(f"hand must be one of {', '.join(sorted(HANDS))} or an MJCF file "
                          f"(.xml); got {cfg.hand!r}")
    s = cfg.search
    population = _number("population", s.population_size, integer=True, low=2)
    search = dataclasses.replace(
        s, population_size=population,
        num_elites=_number("num_elites", s.num_elites, integer=True, nonneg=True,
                           high=population - 1),
        tournament_size=_number("tournament_size", s.tournament_size, integer=True, low=1),
        crossover=_choice("crossover", s.crossover, ["subtree", "uniform"]),
        crossover_rate=_number("crossover_rate", s.crossover_rate, low=0, high=1),
        crossover_groups=_number("crossover_groups", s.crossover_groups, integer=True, low=1),
        mutation=_choice("mutation", s.mutation, ["gaussian", "uniform"]),
        mutation_rate=_number("mutation_rate", s.mutation_rate, low=0, high=1),
        mutation_scale=_number("mutation_scale", s.mutation_scale, positive=True),
        bounds=_choice("bounds", s.bounds, ["reflect", "clip"]))
    run = dict(
        generations=_number("generations", cfg.generations, integer=True, nonneg=True),
        seed=_number("seed", cfg.seed, integer=True, nonneg=True, high=2**32 - 1),
        mutation_scale_final=_number("mutation_scale_final", cfg.mutation_scale_final,
                                     positive=True),
        chunk=_number("chunk", cfg.chunk, integer=True, low=1),
        restarts=_number("restarts", cfg.restarts, integer=True, low=1),
        candidates=_number("candidates", cfg.candidates, integer=True, nonneg=True),
        candidate_distance=_number("candidate_distance", cfg.candidate_distance,
                                   positive=True),
        pick=_choice("pick", cfg.pick, ["fitness", "physics"]),
        squeeze=_choice("squeeze", cfg.squeeze, list(SQUEEZES)))
    if run["pick"] == "physics" and run["restarts"] == 1:
        raise ConfigError("pick = physics chooses among restarts: set restarts to 2 or more")
    weights = None
    if cfg.weights is not None:
        weights = {}
        for k, v in dict(cfg.weights).items():
            if valid_weights is not None and k not in valid_weights:
                raise ConfigError(
                    f"unknown weight name {k!r}; valid names: {', '.join(sorted(valid_weights))}")
            weights[k] = _number(f"weight {k}", v)
    from jaxgrasp.fitness import FitnessParams
    from jaxgrasp.hands import fingertip_radii

    depth = _number("max_penetration", cfg.max_penetration, nonneg=True)
    radius = (None if cfg.sphere_radius is None
              else _number("sphere_radius", cfg.sphere_radius, positive=True))
    if cfg.fingertips is not None and (not isinstance(cfg.fingertips, (list, tuple))
                                       or not all(isinstance(f, str) for f in cfg.fingertips)):
        raise ConfigError(f"fingertips must be a list of names, got {cfg.fingertips!r}")
    hand = make_hand(cfg)
    tip = float(np.max(np.asarray(fingertip_radii(hand))))
    reach = float(FitnessParams().contact_depth)
    if radius is not None and radius + depth <= tip + reach:
        raise ConfigError(
            f"sphere_radius + max_penetration = {radius + depth:g} in must exceed the fingertip "
            f"radius + contact depth = {tip + reach:g} in, or no feasible grasp touches")
    kind = _choice("object", cfg.object, list(OBJECT_KINDS))
    dims = {}
    if kind in ("box", "ellipsoid"):
        dims["size"] = _triple("size", cfg.size, positive=True)
    if kind in ("sphere", "cylinder", "capsule"):
        if cfg.radius is None:
            raise ConfigError(f"a {kind} needs its radius (--radius, in)")
        dims["radius"] = _number("radius", cfg.radius, positive=True)
    if kind in ("cylinder", "capsule"):
        if cfg.height is None:
            raise ConfigError(f"a {kind} needs its height (--height, in)")
        dims["height"] = _number("height", cfg.height, positive=(kind == "cylinder"),
                                 nonneg=True)
    if kind == "mesh":
        if not cfg.mesh or not isinstance(cfg.mesh, str):
            raise ConfigError("a mesh object needs its file (--mesh PATH)")
        dims["scale"] = _number("scale", cfg.scale, positive=True)
    return dataclasses.replace(
        cfg, **dims, position=None if cfg.position is None else _triple("position", cfg.position),
        euler=_triple("euler", cfg.euler), sphere_radius=radius, max_penetration=depth,
        fingertips=None if cfg.fingertips is None else tuple(cfg.fingertips),
        weights=weights, search=search, **run)


_SECTIONS = {"object": {"type", "size", "radius", "height", "mesh", "scale", "position",
                        "euler"},
             "fitness": {"sphere_radius", "max_penetration"}}


def load_toml(path) -> dict:
    """Read a TOML settings file into a flat dict of overrides (ConfigError on any problem)."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"malformed TOML in {path}: {e}") from None
    out: dict[str, Any] = {}
    search_fields = set(SEARCH_KEYS)
    for key, value in data.items():
        if key in ("preset", "hand", "objective", "fingertips", "wrist"):
            out[key] = value
        elif key in _SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{path}: [{key}] must be a table")
            for k, v in value.items():
                if k not in _SECTIONS[key]:
                    raise ConfigError(f"{path}: unknown key {k!r} in [{key}]; "
                                      f"valid keys: {', '.join(sorted(_SECTIONS[key]))}")
                out["object" if k == "type" else k] = v
        elif key == "weights":
            if not isinstance(value, dict):
                raise ConfigError(f"{path}: [weights] must be a table of name = number")
            out["weights"] = dict(value)
        elif key == "search":
            if not isinstance(value, dict):
                raise ConfigError(f"{path}: [search] must be a table")
            unknown = set(value) - search_fields
            if unknown:
                raise ConfigError(f"{path}: unknown key {sorted(unknown)[0]!r} in [search]; "
                                  f"valid keys: {', '.join(sorted(search_fields))}")
            out["search"] = dict(value)
        else:
            raise ConfigError(f"{path}: unknown key {key!r}; valid top-level keys: preset, hand, "
                              "fingertips, wrist, objective, object, fitness, weights, search")
    return out


def resolve(preset: str | None = None, toml: Mapping | None = None,
            flags: Mapping | None = None, valid_weights=None) -> RunConfig:
    """Merge defaults < preset < TOML overrides < flag overrides, then validate.

    ``toml`` and ``flags`` are flat dicts as made by :func:`load_toml` (``search`` a sub-dict);
    a ``None`` value in ``flags`` means "not given".
    """
    toml = dict(toml or {})
    flags = {k: v for k, v in dict(flags or {}).items() if v is not None}
    flag_search = {k: v for k, v in dict(flags.pop("search", {})).items() if v is not None}
    name = preset or flags.pop("preset", None) or toml.get("preset") or "long-vertical"
    flags.pop("preset", None)
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    values: dict[str, Any] = dict(PRESETS[name], preset=name)
    search = dict(toml.pop("search", {}))
    search.update(flag_search)
    values.update({k: v for k, v in toml.items() if k != "preset"})
    values.update(flags)
    if "position" not in flags and "position" not in toml and (
            values.get("hand", "salisbury") != "salisbury"
            or values.get("object", "box") != "box"):
        # the presets' positions are the Salisbury hand's, for their boxes: any other hand or
        # object is placed where the hand reaches
        values["position"] = None
    try:
        cfg = RunConfig.from_dict(dict(values, search=search))
    except TypeError as e:  # an unknown top-level setting
        raise ConfigError(str(e)) from None
    return validate(cfg, valid_weights)
