"""`GraspProblem`: a hand, an object and the fitness, tied to the GA engine (immutable).

Example::

    import jax
    import jaxgrasp

    problem = jaxgrasp.GraspProblem(jaxgrasp.salisbury_hand(),
                                    jaxgrasp.Box(size=(2.0, 1.0, 1.0), position=(0.0, 0.0, 3.0)))
    search = problem.search(population_size=400, generations=5000)
    result = search.run(jax.random.key(0), 5000)
    report = problem.report(result.best_genome)

``problem.fitness(q, obj)`` takes the object as an argument, for ``vmap`` and
:func:`~jaxgrasp.evolve.run_batch` over many objects. Genomes ``q`` are ``[F, J]`` joint
angles, rad, within ``problem.lower/upper``; lengths are inches.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import types
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from jaxgrasp import fitness as fit
from jaxgrasp import metrics
from jaxgrasp import wrist as wrist_mod
from jaxgrasp.evolve import SearchConfig
from jaxgrasp.hands import Hand, salisbury_hand
from jaxgrasp.objectives import objective_weights
from jaxgrasp.objects import GraspObject
from jaxgrasp.search import GraspSearch

__all__ = ["GraspProblem"]


@dataclasses.dataclass(frozen=True, eq=False)
class GraspProblem:
    """An immutable grasp-search problem: hand, object, fitness parameters, weights, rules.

    Args:
        hand: the hand (default :func:`~jaxgrasp.hands.salisbury_hand`).
        obj: the object to grasp (a :class:`~jaxgrasp.objects.GraspObject`, e.g. a
            :class:`~jaxgrasp.objects.Box`), bound for
            :meth:`search` and :meth:`report`; ``None``: pass one to every call.
        objective: the base weights: a name of :data:`~jaxgrasp.objectives.OBJECTIVES`
            (default ``"paper"``, Fernandez & Walker's plain sum) or a ``term -> weight``
            dict (the full specification).
        weights: ``term -> weight`` overriding single weights of ``objective`` (as the CLI's
            ``--weights``; a weight of 0 drops a term). After construction ``weights`` holds
            the full resolved dict. Unknown names raise ``ValueError`` listing the valid ones.
        params: :class:`~jaxgrasp.fitness.FitnessParams` (default ``FitnessParams()``); a
            bound mesh must serve its largest sphere radius (its ``max_radius``; else
            ``ValueError``).
        extra_terms: own terms ``name -> fn(ctx: GraspContext) -> scalar``; a name equal to
            a built-in term replaces it; weight 1 unless ``objective``/``weights`` name it.
        rules: feasibility rules to apply (default all of :data:`~jaxgrasp.fitness.RULES`).
        extra_rules: own rules ``name -> fn(ctx) -> bool`` (True = satisfied).
        wrist: ``"fixed"`` (default: the object at its given pose in the hand frame, the
            paper's setup) or ``"free"``: the palm's pose is searched with the joints
            (:mod:`jaxgrasp.wrist`); genomes are then ``{"joints": [F, J], "wrist": [6]}``,
            the object must be bound, and the rule ``palm_clear`` keeps the palm out of it.

    Hashing is by identity (``eq=False``), so a problem can be a static ``jit`` argument.
    """

    hand: Hand = dataclasses.field(default_factory=salisbury_hand)
    obj: GraspObject | None = None
    objective: str | Mapping[str, float] = "paper"
    weights: Mapping[str, float] | None = None
    params: fit.FitnessParams = dataclasses.field(default_factory=fit.FitnessParams)
    extra_terms: Mapping[str, Callable[[fit.GraspContext], Any]] | None = None
    rules: Sequence[str] | None = None
    extra_rules: Mapping[str, Callable[[fit.GraspContext], Any]] | None = None
    wrist: str = "fixed"

    def __post_init__(self):
        weights, terms = fit.resolve_terms(objective_weights(self.objective, self.weights),
                                           self.extra_terms)
        rules = fit.DEFAULT_RULES if self.rules is None else tuple(self.rules)
        unknown = [r for r in rules if r not in fit.RULES]
        if unknown:
            raise ValueError(f"unknown rules {unknown}; valid rules: {sorted(fit.RULES)}")
        for name, fn in dict(self.extra_rules or {}).items():
            if not callable(fn):
                raise TypeError(f"extra rule {name!r} must be callable(ctx) -> bool")
        set_ = lambda k, v: object.__setattr__(self, k, v)
        extra_rules = dict(self.extra_rules or {})
        if self.wrist not in ("fixed", "free"):
            raise ValueError(f"wrist must be 'fixed' or 'free', got {self.wrist!r}")
        if self.wrist == "free":
            if self.obj is None:
                raise ValueError("a free wrist needs the object bound (its bounds and seeds "
                                 "come from it)")
            geometry = self.obj.geometry()
            set_("_wrist_bounds", wrist_mod.wrist_bounds(self.hand, geometry))
            set_("_wrist_seeds", np.asarray(wrist_mod.seed_wrists(self.hand, geometry, 4096),
                                            np.float32))
            extra_rules.setdefault("palm_clear", wrist_mod.palm_clear_rule(self.hand))
        _check_sphere_radius(self.obj, self.params)
        if not isinstance(self.objective, str):
            set_("objective", types.MappingProxyType(dict(self.objective)))
        set_("weights", types.MappingProxyType(weights))
        set_("extra_terms", types.MappingProxyType(dict(self.extra_terms or {})))
        set_("rules", rules)
        set_("extra_rules", types.MappingProxyType(extra_rules))
        set_("_terms", types.MappingProxyType(terms))
        set_("_active", types.MappingProxyType({k: v for k, v in weights.items() if v != 0.0}))
        set_("_evaluate_jit", jax.jit(functools.partial(self._evaluate, params=self.params)))
        set_("_lock", threading.Lock())
        set_("_reports", {})  # compiled report programs, by object shapes and thick promise

    @property
    def lower(self):
        """Lower genome bounds: ``[F, J]`` the hand's lower joint limits (rad); with a free
        wrist ``{"joints": [F, J], "wrist": [6]}`` (in, rad)."""
        if self.wrist == "free":
            return {"joints": self.hand.lower,
                    "wrist": jnp.asarray(self._wrist_bounds.lower, jnp.float32)}
        return self.hand.lower

    @property
    def upper(self):
        """Upper genome bounds, as :attr:`lower`."""
        if self.wrist == "free":
            return {"joints": self.hand.upper,
                    "wrist": jnp.asarray(self._wrist_bounds.upper, jnp.float32)}
        return self.hand.upper

    @property
    def genome_shape(self) -> tuple[int, int]:
        """``(F, J)``, the joint angles' shape."""
        return tuple(self.hand.lower.shape)

    def _genome_spec(self):
        joints = jax.ShapeDtypeStruct(self.genome_shape, jnp.float32)
        if self.wrist == "free":
            return {"joints": joints, "wrist": jax.ShapeDtypeStruct((6,), jnp.float32)}
        return joints

    def pose(self, genome, obj=None):
        """``(q [F, J], obj)``: a genome's joint angles and the object as the hand sees it
        (with a free wrist: moved by the inverse of the wrist pose, :mod:`jaxgrasp.wrist`)."""
        obj = self._object(obj)
        if self.wrist == "free":
            q = jnp.reshape(jnp.asarray(genome["joints"]), self.genome_shape)
            return q, wrist_mod.object_in_hand(obj, jnp.asarray(genome["wrist"], jnp.float32))
        return genome, obj

    def init_transform(self):
        """The engine's ``init_transform`` (:class:`~jaxgrasp.evolve.GeneticSearch`): with a
        free wrist each initial genome takes a wrist seed facing the object
        (:func:`jaxgrasp.wrist.seed_wrists`, chosen by its first wrist draw) and uniform joint
        angles; ``None`` for a fixed wrist (uniform draws)."""
        if self.wrist != "free":
            return None
        seeds = jnp.asarray(self._wrist_seeds)
        lo, _ = jax.flatten_util.ravel_pytree(self.lower)
        hi, _ = jax.flatten_util.ravel_pytree(self.upper)

        def transform(u):  # flat order: joints (F * J), then wrist (6)
            base = lo + u * (hi - lo)
            i = jnp.minimum((u[:, -6] * seeds.shape[0]).astype(jnp.int32), seeds.shape[0] - 1)
            return base.at[:, -6:].set(seeds[i])

        return transform

    def _object(self, obj):
        if obj is None:
            obj = self.obj
        if obj is None:
            raise ValueError("no object: pass one, or bind it (GraspProblem(hand, obj))")
        return obj

    def params_for(self, obj=None) -> fit.FitnessParams:
        """``params`` with the ``thick_box`` promise made where ``obj`` (default the bound
        object) is concrete and every half extent is at least every sphere radius (then the
        sphere area computes only the three faces near each fingertip: exact and faster)."""
        obj = self._object(obj)
        size = getattr(obj, "size", None)
        if self.params.thick_box or size is None or isinstance(size, jax.core.Tracer):
            return self.params
        radius = np.max(np.asarray(self.params.sphere_radius, np.float64))
        if np.min(np.asarray(size, np.float64)) / 2.0 >= radius:
            return self.params._replace(thick_box=True)
        return self.params

    def context(self, q: jax.Array, obj=None, params=None) -> fit.GraspContext:
        """The :class:`~jaxgrasp.fitness.GraspContext` of genome ``q [F, J]`` (or ``[F*J]``)
        and ``obj`` (default the bound object)."""
        q, obj = self.pose(q, obj)
        return fit.make_context(self.hand, q, obj, self.params if params is None else params)

    def contact_layout(self, genome, obj=None) -> jax.Array:
        """``[F, 4]`` where a grasp touches: per fingertip 1.0 if its sphere touches the
        object (:func:`jaxgrasp.metrics.grasp_contacts`) else 0.0, then its centre in the
        object's own frame (in; the frame of the object's ``pose()``, or its ``position`` and
        ``rotation``), so a free wrist's palm pose shows in it. Candidates are distinct when
        their layouts are (:func:`jaxgrasp.candidates.layout_distance`)."""
        q, seen = self.pose(genome, obj)
        ctx = fit.make_context(self.hand, q, seen, self.params)
        _, _, active, _ = metrics.grasp_contacts(ctx)
        position, rotation = (seen.pose() if hasattr(seen, "pose")
                              else (seen.position, seen.rotation))
        local = (ctx.kin.fingertips - position) @ jnp.asarray(rotation, jnp.float32)
        return jnp.concatenate([active[:, None].astype(jnp.float32), local], axis=-1)

    def fitness(self, q: jax.Array, obj=None, params=None):
        """``(value, feasible)`` of one genome: the function the engine vmaps.

        Args:
            q: ``[F, J]`` joint angles, rad (a flat ``[F*J]`` vector is accepted).
            obj: the object (vmap over it for many); default the bound one, a constant of
                the trace.
            params: default ``self.params``.

        Returns:
            ``value``: float32 scalar, the weighted sum of the terms of non-zero weight
            (computed whether or not the grasp is feasible); ``feasible``: bool scalar.
        """
        ctx = self.context(q, obj, params)
        value = fit.weighted_sum(ctx, self._active, self._terms)
        feasible, _ = fit.feasibility(ctx, self.rules, self.extra_rules)
        return value, feasible

    def evaluate(self, q: jax.Array, obj=None) -> dict:
        """Every term and rule of one genome (arrays; traceable inside ``jit``/``vmap``).

        Returns a dict with ``'fitness'`` (weighted total), ``'feasible'`` (bool),
        ``'components'`` (raw value of every term, weighted or not), ``'weights'``,
        ``'rules'`` (per-rule bool, True = satisfied) and ``'kinematics'``
        (:class:`~jaxgrasp.kinematics.Kinematics`). Compiled on the first call for each
        shape of ``q``; under ``jax.disable_jit()`` it runs op by op.
        """
        out = self._evaluate_jit(q, self._object(obj))
        out["weights"] = dict(self.weights)
        return out

    def _evaluate(self, q, obj, params) -> dict:
        ctx = self.context(q, obj, params)
        components = {name: jnp.asarray(fn(ctx)) for name, fn in self._terms.items()}
        total = jnp.zeros((), dtype=ctx.kin.fingertips.dtype)
        for name, w in self._active.items():
            total = total + w * components[name].astype(total.dtype)
        feasible, reasons = fit.feasibility(ctx, self.rules, self.extra_rules)
        return {"fitness": total, "feasible": feasible, "components": components,
                "rules": reasons, "kinematics": ctx.kin}

    def quality(self, q: jax.Array, obj=None, params=None) -> dict:
        """Literature metrics of one grasp at full accuracy (traceable; arrays).

        ``epsilon``: signed Ferrari-Canny Q1 of the fingertip contacts (object-centre
        reference, torque scale = its largest centre-surface distance); ``force_closure``;
        ``grasp_isotropy``: least singular value of the grasp matrix; ``fingers_touching``:
        fingertips touching the object; ``all_spheres_touch``.
        """
        obj = self._object(obj)
        ctx = self.context(q, obj, params)
        points, normals, active, model = metrics.grasp_contacts(ctx)
        center = ctx.obj.center
        q1 = metrics.epsilon_quality(points, normals, center, model, mask=active)
        return {
            "epsilon": q1,
            "force_closure": metrics.force_closure(points, normals, center, model,
                                                   mask=active, q1=q1),
            "grasp_isotropy": metrics.grasp_isotropy_term(points, normals, active, center,
                                                          model),
            "fingers_touching": jnp.sum(active),
            "all_spheres_touch": fit.all_spheres_touch(ctx),
        }

    def _report_values(self, q, obj, params):
        # one program: what the evaluation and the metrics share (kinematics, contacts)
        # compiles once
        return self._evaluate(q, obj, params), self.quality(q, obj, params)

    def compile_report(self, obj=None) -> Callable:
        """The compiled program of :meth:`report` for ``obj``'s shapes (default the bound
        object), ``f(q, obj) -> (evaluation, quality)``: compiled once per shape and kept
        (thread-safe, so it can be compiled ahead, in another thread)."""
        obj = self._object(obj)
        params = self.params_for(obj)
        leaves, tree = jax.tree_util.tree_flatten(obj)
        spec = (tree, tuple((np.shape(x), jnp.result_type(x)) for x in leaves),
                params.thick_box)
        with self._lock:
            if spec not in self._reports:
                genome = self._genome_spec()
                program = jax.jit(functools.partial(self._report_values, params=params))
                self._reports[spec] = program.lower(genome, obj).compile()
            return self._reports[spec]

    def _genome_arrays(self, genome):
        if self.wrist == "free":
            return {"joints": jnp.asarray(genome["joints"], jnp.float32).reshape(self.genome_shape),
                    "wrist": jnp.asarray(genome["wrist"], jnp.float32).reshape(6)}
        return jnp.asarray(genome, jnp.float32).reshape(self.genome_shape)

    def report(self, genome, obj=None) -> dict:
        """The full report of one grasp as plain Python values (JSON-ready), one compiled
        program (:meth:`compile_report`).

        Returns a dict: ``fitness`` (float), ``feasible`` (bool), ``components`` (raw value
        of every term), ``weights``, ``rules`` (``name -> bool``, True = satisfied),
        ``quality`` (:meth:`quality`: ``epsilon``, ``force_closure``, ``grasp_isotropy``,
        ``fingers_touching``, ``all_spheres_touch``), and ``joint_angles [F][J]`` (rad),
        ``fingertips [F][3]`` (in) and ``distal_directions [F][3]`` (unit); with a free
        wrist also ``wrist`` (``position`` in, ``rotvec`` rad, ``rotation``: the hand's pose in
        the object's given frame) and ``object_in_hand`` (the object's pose in the hand frame).
        """
        obj = self._object(obj)
        q = self._genome_arrays(genome)
        ev, quality = jax.device_get(self.compile_report(obj)(q, obj))
        return self._report_dict(jax.device_get(q), ev, quality, obj)

    def reports(self, genomes: Sequence, obj=None) -> list[dict]:
        """:meth:`report` of many grasps: every call of the one compiled program is
        dispatched before any result is read, and all come to the host in one transfer (so
        that K candidates wait for the device once, not K times)."""
        obj = self._object(obj)
        program = self.compile_report(obj)
        rows = [self._genome_arrays(g) for g in genomes]
        values = jax.device_get([program(q, obj) for q in rows])
        return [self._report_dict(q, ev, quality, obj)
                for q, (ev, quality) in zip(jax.device_get(rows), values, strict=True)]

    def _report_dict(self, q, ev, quality, obj) -> dict:
        """The JSON-ready report of one grasp from its host arrays (:meth:`report`)."""
        out = {
            "fitness": float(ev["fitness"]),
            "feasible": bool(ev["feasible"]),
            "components": {k: float(v) for k, v in ev["components"].items()},
            "weights": dict(self.weights),
            "rules": {k: bool(v) for k, v in ev["rules"].items()},
            "quality": {k: (bool(v) if v.dtype == bool else float(v) if v.ndim == 0 else
                            np.asarray(v).tolist()) for k, v in quality.items()},
            "joint_angles": np.asarray(q["joints"] if self.wrist == "free" else q,
                                       float).tolist(),
            "fingertips": np.asarray(ev["kinematics"].fingertips, float).tolist(),
            "distal_directions": np.asarray(ev["kinematics"].distal_directions,
                                            float).tolist(),
        }
        if self.wrist == "free":
            w = np.asarray(q["wrist"], float)
            seen = self.pose(q, obj)[1].geometry()  # its pose in the hand frame
            out["wrist"] = {"position": w[:3].tolist(), "rotvec": w[3:].tolist(),
                            "rotation": np.asarray(wrist_mod.rotvec_matrix(
                                jnp.asarray(q["wrist"][3:])), float).tolist()}
            out["object_in_hand"] = {"position": np.asarray(seen.position, float).tolist(),
                                     "rotation": np.asarray(seen.rotation, float).tolist()}
        return out

    def search(self, generations: int = 5000, *, config: SearchConfig | None = None,
               mutation_scale_final: float | None = 0.01, thick_box: bool | None = None,
               **settings) -> GraspSearch:
        """The CLI's genetic search of this problem, bound to its object.

        Args:
            generations: the length of the run: the mutation scale decays exponentially
                from ``mutation_scale`` at generation 0 to ``mutation_scale_final`` at
                ``generations`` (optax ``exponential_decay``), so ``search.run`` runs
                exactly these (:class:`~jaxgrasp.search.GraspSearch`).
            config: a :class:`~jaxgrasp.evolve.SearchConfig` (default ``SearchConfig()``,
                the paper's settings and the CLI's defaults); ``settings`` override fields
                of it (``population_size=400``, ``num_elites=2``, ...).
            mutation_scale_final: ``None``: a constant ``mutation_scale`` (a schedule given
                as ``mutation_scale`` is used as it is).
            thick_box: whether the fitness may assume every object it sees is as thick as
                the sphere radius (:class:`~jaxgrasp.fitness.FitnessParams`); default
                :meth:`params_for` the bound object. Pass False to search thinner objects
                (``search.run(key, n, other)``) with this search.
        """
        import optax

        config = dataclasses.replace(config or SearchConfig(), **settings)
        if not config.maximize:
            raise ValueError("the grasp fitness is maximised: maximize must be True")
        scale = config.mutation_scale
        if mutation_scale_final is not None and not callable(scale):
            if not isinstance(scale, (int, float)):
                raise ValueError("mutation_scale_final needs a scalar mutation_scale (or pass "
                                 "mutation_scale_final=None)")
            scale = optax.exponential_decay(scale, max(int(generations), 1),
                                            mutation_scale_final / scale)
        config = dataclasses.replace(config, mutation_scale=scale)
        params = self.params if self.obj is None else self.params_for()
        if thick_box is not None:
            params = params._replace(thick_box=bool(thick_box))
        return GraspSearch(self, generations, functools.partial(self.fitness, params=params),
                           () if self.obj is None else (self.obj,),
                           init_transform=self.init_transform(),
                           **{f.name: getattr(config, f.name)
                              for f in dataclasses.fields(config)})

    def replace(self, **changes) -> GraspProblem:
        """A copy with some fields changed. A new ``objective`` without ``weights`` drops the
        overrides; new ``weights`` override the objective's (not the current) weights."""
        current = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        current["weights"] = None if "objective" in changes else current["weights"]
        current.update(changes)
        for k in ("weights", "extra_terms", "extra_rules"):
            if current[k] is not None:
                current[k] = dict(current[k])
        if "extra_terms" in changes and "weights" not in changes and current["weights"]:
            valid = set(fit.TERMS) | set(current["extra_terms"] or {})
            current["weights"] = {k: v for k, v in current["weights"].items() if k in valid}
        return GraspProblem(**current)


def _check_sphere_radius(obj, params) -> None:
    """ValueError where a bound mesh's tables do not serve the largest virtual sphere (its
    areas would be NaN); skipped for traced parameters."""
    limit = getattr(getattr(obj, "info", None), "max_radius", None)
    if getattr(obj, "kind", None) != "mesh" or limit is None:
        return
    try:
        largest = float(np.max(np.asarray(params.sphere_radius, np.float64)))
    except jax.errors.TracerArrayConversionError:
        return
    if largest > limit * (1 + 1e-6):
        raise ValueError(f"sphere radius {largest:g} in is larger than the {limit:g} in that "
                         f"the mesh's tables serve; load it with max_radius >= {largest:g}")
