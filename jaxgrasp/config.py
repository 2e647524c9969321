"""Run settings: defaults, the paper's presets, TOML files and validation.

Precedence, lowest first: built-in defaults < preset < TOML file (``--config``) < command-line
flags. Every value is validated here, so a bad setting fails with one clear ``ConfigError`` line
before anything is compiled. Units: inches and degrees (``euler``) at this boundary.

TOML layout (every key optional; unknown keys are errors)::

    preset = "long-vertical"
    hand = "salisbury"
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
    ...                            # every field of SearchSettings
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["ConfigError", "OBJECTIVES", "PRESETS", "RunConfig", "SearchSettings", "load_toml",
           "objective_weights", "resolve"]


class ConfigError(ValueError):
    """A setting is missing, malformed or out of range (one line, shown to the user as is)."""


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """GA settings (see :class:`jaxgrasp.evolve.SearchConfig`); defaults follow the paper."""

    population: int = 400
    generations: int = 5000
    seed: int = 0
    num_elites: int = 2
    tournament_size: int = 3
    crossover: str = "subtree"
    crossover_rate: float = 0.9
    crossover_groups: int = 1
    mutation: str = "gaussian"
    mutation_rate: float = 1.0 / 9.0
    mutation_scale: float = 0.1  # fraction of each joint's range, at generation 0
    mutation_scale_final: float = 0.01  # annealed exponentially to this by the last generation
    bounds: str = "reflect"
    chunk: int = 250  # generations per compiled chunk (progress, checkpoints); no effect on results
    restarts: int = 1  # independent searches (one batched call); the best one is reported
    # which restart is reported: "fitness" (the engine's best) or "physics" (the best one, in
    # the engine's ranking, that passes the MuJoCo hold test; needs restarts > 1)
    pick: str = "fitness"

    def to_dict(self) -> dict:
        """The settings as a dict. ``restarts`` only when > 1 and ``pick`` only when not
        "fitness", so that a single-search run writes (result.json, run_config.json) exactly
        what versions without them wrote."""
        d = dataclasses.asdict(self)
        if d["restarts"] == 1:
            del d["restarts"]
        if d["pick"] == "fitness":
            del d["pick"]
        return d


@dataclasses.dataclass(frozen=True)
class RunConfig:
    preset: str = "long-vertical"
    hand: str = "salisbury"
    size: tuple = (1.0, 1.0, 6.0)
    position: tuple = (0.0, 0.0, 3.75)
    euler: tuple = (0.0, 0.0, 0.0)
    sphere_radius: float = 0.375  # = the fingertip radius: a touching sphere is a touching finger
    max_penetration: float = 0.05
    objective: str = "paper"  # the base weights: one of OBJECTIVES
    weights: Mapping[str, float] | None = None  # overrides of single weights, name -> value
    search: SearchSettings = SearchSettings()

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["weights"] = None if self.weights is None else dict(self.weights)
        d["search"] = self.search.to_dict()
        return d

    @staticmethod
    def from_dict(d: Mapping) -> RunConfig:
        d = dict(d)
        d["search"] = SearchSettings(**d.get("search", {}))
        for k in ("size", "position", "euler"):
            if k in d:
                d[k] = tuple(d[k])
        return RunConfig(**d)

    def rotation(self) -> np.ndarray:
        """Hand-from-object rotation of ``euler`` (extrinsic X, then Y, then Z; degrees)."""
        return euler_to_matrix(self.euler)


def euler_to_matrix(euler_deg) -> np.ndarray:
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


# Base weights by objective; --weights / [weights] override single entries. "paper" is the
# paper's plain sum (jaxgrasp.fitness.DEFAULT_WEIGHTS); "epsilon" is the Ferrari-Canny Q1.
OBJECTIVES = ("paper", "paper+epsilon", "epsilon", "physical", "hold", "hold-fc")


def objective_weights(objective: str, overrides: Mapping[str, float] | None = None) -> dict:
    """The full weight dict of an objective with single weights overridden."""
    from jaxgrasp import fitness

    base = dict(fitness.DEFAULT_WEIGHTS)
    if objective == "paper+epsilon":
        base["epsilon"] = EPSILON_WEIGHT
    elif objective == "epsilon":
        base = {"epsilon": 1.0}
    elif objective == "physical":
        base = dict(PHYSICAL_WEIGHTS)
    elif objective == "hold":
        base = dict(HOLD_WEIGHTS)
    elif objective == "hold-fc":
        base = dict(HOLD_FC_WEIGHTS)
    base.update(dict(overrides or {}))
    return base


# "physical": what held in the MuJoCo hold test. Q1 for a force-closure wrench space, the
# sphere area for firm fingertip contact (pressed to the penetration limit) and a penalty per
# contact plane, so that fingertips sit on faces rather than on edges and corners (the paper
# rewards corners; in physics a corner contact slips off as soon as the fingers squeeze).
PHYSICAL_WEIGHTS = {"epsilon": 1.0, "sphere_area": 5.0, "contact_planes": -1.0}

# "hold": "physical" plus the two terms that model why its grasps still failed the hold test
# (docs/physics.md, "Why grasps fail"): the squeeze's predicted object rotation (rad,
# penalised) and the fingertip contacts' distance from face edges (in, rewarded).
# (Q1 as "epsilon_fc", 11x as steep below 0, was tried and held less often: 8/14 against
# 11/14 on the same 1000-generation CPU searches; benchmarks/RESULTS.md.)
HOLD_WEIGHTS = {"epsilon": 1.0, "sphere_area": 5.0, "contact_planes": -1.0,
                "face_margin": 1.0, "squeeze_rotation": -2.0}

# "hold-fc": "hold" plus a step of FORCE_CLOSURE_BONUS for a fitness Q1 >= 0.05
# (fitness.force_closure_bonus): every grasp that failed "hold" in the hold test was not
# force closure, and 0.5 is about what the other terms of a grasp that is not force closure
# can gain over one that is (docs/physics.md).  Measured: 11/14 held, the same as "hold", on
# the same 1000-generation CPU protocol (benchmarks/RESULTS.md): two searches never reached
# force closure, so "hold" stays the recommended objective (one Q1 evaluation, not two).
FORCE_CLOSURE_BONUS = 0.5
HOLD_FC_WEIGHTS = {**HOLD_WEIGHTS, "force_closure_bonus": FORCE_CLOSURE_BONUS}

# Q1 is a small number (a fraction of one unit wrench) next to the paper's terms (inches^2,
# counts); this weight puts a force-closure grasp's typical Q1 on the scale of the other terms.
EPSILON_WEIGHT = 20.0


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
    _choice("hand", cfg.hand, sorted(HANDS))
    s = cfg.search
    search = SearchSettings(
        population=_number("population", s.population, integer=True, low=2),
        generations=_number("generations", s.generations, integer=True, nonneg=True),
        seed=_number("seed", s.seed, integer=True, nonneg=True, high=2**32 - 1),
        num_elites=_number("num_elites", s.num_elites, integer=True, nonneg=True,
                           high=s.population - 1 if isinstance(s.population, int) else None),
        tournament_size=_number("tournament_size", s.tournament_size, integer=True, low=1),
        crossover=_choice("crossover", s.crossover, ["subtree", "uniform"]),
        crossover_rate=_number("crossover_rate", s.crossover_rate, low=0, high=1),
        crossover_groups=_number("crossover_groups", s.crossover_groups, integer=True, low=1),
        mutation=_choice("mutation", s.mutation, ["gaussian", "uniform"]),
        mutation_rate=_number("mutation_rate", s.mutation_rate, low=0, high=1),
        mutation_scale=_number("mutation_scale", s.mutation_scale, positive=True),
        mutation_scale_final=_number("mutation_scale_final", s.mutation_scale_final,
                                     positive=True),
        bounds=_choice("bounds", s.bounds, ["reflect", "clip"]),
        chunk=_number("chunk", s.chunk, integer=True, low=1),
        restarts=_number("restarts", s.restarts, integer=True, low=1),
        pick=_choice("pick", s.pick, ["fitness", "physics"]),
    )
    if search.pick == "physics" and search.restarts == 1:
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

    radius = _number("sphere_radius", cfg.sphere_radius, positive=True)
    depth = _number("max_penetration", cfg.max_penetration, nonneg=True)
    tip = float(HANDS[cfg.hand]().fingertip_radius)
    reach = float(FitnessParams().contact_depth)
    if radius + depth <= tip + reach:
        raise ConfigError(
            f"sphere_radius + max_penetration = {radius + depth:g} in must exceed the fingertip "
            f"radius + contact depth = {tip + reach:g} in, or no feasible grasp touches")
    return dataclasses.replace(
        cfg, size=_triple("size", cfg.size, positive=True),
        position=_triple("position", cfg.position), euler=_triple("euler", cfg.euler),
        sphere_radius=_number("sphere_radius", cfg.sphere_radius, positive=True),
        max_penetration=_number("max_penetration", cfg.max_penetration, nonneg=True),
        weights=weights, search=search)


_SECTIONS = {"object": {"size", "position", "euler"},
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
    search_fields = {f.name for f in dataclasses.fields(SearchSettings)}
    for key, value in data.items():
        if key in ("preset", "hand", "objective"):
            out[key] = value
        elif key in _SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{path}: [{key}] must be a table")
            for k, v in value.items():
                if k not in _SECTIONS[key]:
                    raise ConfigError(f"{path}: unknown key {k!r} in [{key}]; "
                                      f"valid keys: {', '.join(sorted(_SECTIONS[key]))}")
                out[k] = v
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
                              "object, fitness, weights, search")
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
    unknown_search = set(search) - {f.name for f in dataclasses.fields(SearchSettings)}
    if unknown_search:
        raise ConfigError(f"unknown search setting {sorted(unknown_search)[0]!r}")
    values["search"] = SearchSettings(**search)
    return validate(RunConfig(**values), valid_weights)
