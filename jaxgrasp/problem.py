"""`GraspProblem`: ties a hand and the fitness to the GA engine (immutable, jit/vmap ready).

Example::

    from jaxgrasp.problem import GraspProblem
    from jaxgrasp.objects import Box
    problem = GraspProblem()                                  # Salisbury hand, paper weights
    box = Box(size=(2.0, 1.0, 1.0), position=(0.0, 0.0, 3.0))
    value, feasible = jax.vmap(problem.fitness, in_axes=(0, None))(population, box)

``population`` has shape ``[P, F, J]`` (radians, within ``problem.lower/upper``).
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from jaxgrasp import fitness as fit
from jaxgrasp.hands import Hand, salisbury_hand
from jaxgrasp.objects import Box

__all__ = ["GraspProblem"]


@dataclasses.dataclass(frozen=True, eq=False)
class GraspProblem:
    """An immutable grasp-search problem: hand + fitness parameters + weights + rules.

    Args:
        hand: the hand (default :func:`~jaxgrasp.hands.salisbury_hand`).
        params: :class:`~jaxgrasp.fitness.FitnessParams` (default ``FitnessParams()``).
        weights: ``name -> weight``; ``None`` = :data:`~jaxgrasp.fitness.DEFAULT_WEIGHTS`
            (the paper's plain sum, angle spread weighted -1).  A given dict is the full
            specification: built-in terms it omits are dropped (as is a weight of 0).
            Unknown names raise ``ValueError`` listing the valid names.
        extra_terms: own terms ``name -> fn(ctx: GraspContext) -> scalar``; a name equal to
            a built-in term replaces it; weight 1 unless ``weights`` names it.
        rules: feasibility rules to apply (default all of
            :data:`~jaxgrasp.fitness.RULES`).
        extra_rules: own rules ``name -> fn(ctx) -> bool`` (True = satisfied).

    Hashing is by identity (``eq=False``), so a problem can be a static ``jit`` argument.
    """

    hand: Hand = dataclasses.field(default_factory=salisbury_hand)
    params: fit.FitnessParams = dataclasses.field(default_factory=fit.FitnessParams)
    weights: Mapping[str, float] | None = None
    extra_terms: Mapping[str, Callable[[fit.GraspContext], Any]] | None = None
    rules: Sequence[str] | None = None
    extra_rules: Mapping[str, Callable[[fit.GraspContext], Any]] | None = None

    def __post_init__(self):
        weights, terms = fit.resolve_terms(self.weights, self.extra_terms)
        rules = fit.DEFAULT_RULES if self.rules is None else tuple(self.rules)
        unknown = [r for r in rules if r not in fit.RULES]
        if unknown:
            raise ValueError(f"unknown rules {unknown}; valid rules: {sorted(fit.RULES)}")
        for name, fn in dict(self.extra_rules or {}).items():
            if not callable(fn):
                raise TypeError(f"extra rule {name!r} must be callable(ctx) -> bool")
        set_ = lambda k, v: object.__setattr__(self, k, v)
        set_("weights", types.MappingProxyType(weights))
        set_("extra_terms", types.MappingProxyType(dict(self.extra_terms or {})))
        set_("rules", rules)
        set_("extra_rules", types.MappingProxyType(dict(self.extra_rules or {})))
        set_("_terms", types.MappingProxyType(terms))
        set_("_active", types.MappingProxyType({k: v for k, v in weights.items() if v != 0.0}))
        set_("_report", jax.jit(self._report_impl))

    @property
    def lower(self) -> jax.Array:
        """``[F, J]`` lower genome bounds = the hand's lower joint limits, rad."""
        return self.hand.lower

    @property
    def upper(self) -> jax.Array:
        """``[F, J]`` upper genome bounds = the hand's upper joint limits, rad."""
        return self.hand.upper

    @property
    def genome_shape(self) -> tuple[int, int]:
        """``(F, J)``."""
        return tuple(self.hand.lower.shape)

    def context(self, q: jax.Array, box: Box) -> fit.GraspContext:
        """The :class:`~jaxgrasp.fitness.GraspContext` of genome ``q [F, J]`` (or ``[F*J]``)."""
        return fit.make_context(self.hand, q, box, self.params)

    def fitness(self, q: jax.Array, box: Box):
        """``(value, feasible)`` of one genome — the function the engine vmaps.

        Args:
            q: ``[F, J]`` joint angles, rad (a flat ``[F*J]`` vector is accepted).
            box: the object (a :class:`~jaxgrasp.objects.Box`; vmap over it for many).

        Returns:
            ``value``: float32 scalar, the weighted sum of the active terms (computed
            whether or not the grasp is feasible); ``feasible``: bool scalar.
        """
        ctx = self.context(q, box)
        value = fit.weighted_sum(ctx, self._active, self._terms)
        feasible, _ = fit.feasibility(ctx, self.rules, self.extra_rules)
        return value, feasible

    def evaluate(self, q: jax.Array, box: Box) -> dict:
        """Full report of one genome.

        Returns a dict with ``'fitness'`` (weighted total), ``'feasible'`` (bool),
        ``'components'`` (raw value of every term, weighted or not), ``'weights'``,
        ``'rules'`` (per-rule bool, True = satisfied) and ``'kinematics'``
        (:class:`~jaxgrasp.kinematics.Kinematics`).

        Compiled on the first call for each shape of ``q`` (it computes every term, weighted
        or not: on the 2-core CPU with Python 3.11 about 8 s to compile, then milliseconds a
        call, against 14 s a call op by op); traceable inside ``jit``/``vmap``; under
        ``jax.disable_jit()`` it runs op by op.
        """
        report = self._report(q, box)
        report["weights"] = dict(self.weights)
        return report

    def _report_impl(self, q: jax.Array, box: Box) -> dict:
        ctx = self.context(q, box)
        components = {name: jnp.asarray(fn(ctx)) for name, fn in self._terms.items()}
        total = jnp.zeros((), dtype=ctx.kin.fingertips.dtype)
        for name, w in self._active.items():
            total = total + w * components[name].astype(total.dtype)
        feasible, reasons = fit.feasibility(ctx, self.rules, self.extra_rules)
        return {
            "fitness": total,
            "feasible": feasible,
            "components": components,
            "rules": reasons,
            "kinematics": ctx.kin,
        }

    def replace(self, **changes) -> GraspProblem:
        """A copy with some fields changed (``dataclasses.replace``)."""
        current = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        current.update(changes)
        for k in ("weights", "extra_terms", "extra_rules"):
            if current[k] is not None:
                current[k] = dict(current[k])
        if "extra_terms" in changes and "weights" not in changes:
            valid = set(fit.TERMS) | set(current["extra_terms"] or {})
            current["weights"] = {k: v for k, v in current["weights"].items() if k in valid}
        return GraspProblem(**current)
