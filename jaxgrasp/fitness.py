"""The paper's grasp fitness (Fernandez & Walker, s. 4-5), assembled from its parts.

* :mod:`jaxgrasp.geometry`: geometry primitives (disc-rectangle areas, segment distances).
* :mod:`jaxgrasp.objects`: the object interface every term and rule uses; the box.
* :mod:`jaxgrasp.terms`: one function ``term(ctx) -> scalar`` per component.
* :mod:`jaxgrasp.rules`: the feasibility rules ``rule(ctx) -> bool``.

This module holds the context they all read (:class:`GraspContext`, made once per genome by
:func:`make_context`), the weighted sum and feasibility.  The total is the plain weighted
sum ``sum_k w_k * term_k(ctx)`` (paper section 5 adds inches^2, radians and counts;
:data:`DEFAULT_WEIGHTS` reproduces it with the angle-spread term negated so that a small
spread is rewarded).  Feasibility (paper 4.6: "configurations with an intersection are
deleted") is reported separately by :func:`feasibility`.

Units: inches, square inches, radians, counts.  Everything is float32 friendly, jit/vmap
friendly, branch-free and never NaN for finite inputs.  Under ``jit`` XLA removes whatever
the selected terms do not use.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.geometry import (
    disc_rectangle_area,
    point_segment_distance2,
    segment_box_distance,
    segment_box_gap2,
    segment_distance2,
    segment_hits_box,
)
from jaxgrasp.hands import Hand
from jaxgrasp.kinematics import (
    Kinematics,
    KinematicsParts,
    forward_kinematics_parts,
    kinematics_from_parts,
)
from jaxgrasp.objects import Box, face_areas, sphere_area, thick_box
from jaxgrasp.rules import DEFAULT_RULES, RULES, feasibility
from jaxgrasp.terms import (
    DEFAULT_WEIGHTS,
    TERMS,
    WORST_ANGLE_SPREAD,
    all_spheres_touch,
    angle_spread,
    contact_planes,
    epsilon,
    face_margin,
    raccoon_angle,
    sphere_area_term,
    squeeze_rotation,
    triangle_area,
)

__all__ = [
    "FitnessParams",
    "default_params",
    "GraspContext",
    "make_context",
    "TERMS",
    "DEFAULT_WEIGHTS",
    "RULES",
    "DEFAULT_RULES",
    "resolve_terms",
    "weighted_sum",
    "feasibility",
    "evaluate",
    # the terms and rules, re-exported so that one namespace holds the whole fitness
    "all_spheres_touch",
    "sphere_area_term",
    "triangle_area",
    "angle_spread",
    "contact_planes",
    "raccoon_angle",
    "epsilon",
    "face_margin",
    "squeeze_rotation",
    "WORST_ANGLE_SPREAD",
    "sphere_area",
    "face_areas",
    "thick_box",
    "disc_rectangle_area",
    "segment_distance2",
    "point_segment_distance2",
    "segment_hits_box",
    "segment_box_gap2",
    "segment_box_distance",
]

class FitnessParams(NamedTuple):
    """Numeric parameters of the fitness and the feasibility rules (a pytree).

    Attributes:
        sphere_radius: virtual-sphere radius, in; a scalar or one per finger ``[F]``.
            Default 0.375 in = the Salisbury fingertip radius, so a sphere touches the
            object exactly when the rubber fingertip does (the paper tunes it for tighter or
            looser grasps; larger spheres reward fingertips that stop short of the object).
        max_penetration: largest allowed fingertip penetration depth into the object,
            ``fingertip_radius - signed_distance(tip)``, in.  Default 0.05 in (1.3 mm: soft
            fingers sink a little, paper 4.6; a MuJoCo hold test of rigid fingers starts
            clean at about 1 mm, the field's target).
        min_tip_separation: fingertip centres closer than this are an intersection (paper
            rule 1), in.  ``None`` (default) means the sum of the two fingertip radii.
        max_link_depth: largest allowed depth of a link capsule's surface inside the
            object, in (default 1/32 in = 0.8 mm: links are rigid).
        max_planes_per_sphere: per-sphere cap of the contact-plane count (paper: 3).
        finger_roles: ``(finger1, finger2, thumb)`` finger indices used by the triangle
            terms and the paper's layout rules instead of the hand's declared roles
            (default ``None``: the hand's :class:`~jaxgrasp.hands.FingerRoles`).
        contact_gate: when true (default), the triangle terms count only for a grasp whose
            every virtual sphere touches the object: otherwise ``triangle_area`` is 0 and
            ``angle_spread`` its worst value ``pi sqrt(2) / 3``. Without the gate the
            paper's plain sum is maximised by spreading the open hand as wide as it goes
            (the open hand's triangle is far larger than the at most ``3 pi R^2`` of sphere
            area a contact earns); the paper's triangle is that of a grasp.
        contact_depth: how far a virtual sphere must reach past a face (its distance to the
            face rectangle ``< R - contact_depth``) for that face to count as touched by
            ``contact_planes``, ``raccoon_angle`` and the contact gate; in, default 1/64
            (0.4 mm).
            With 0 a sphere grazing a corner tangentially would "grab" three planes with no
            contact area at all, which the search exploits.
        palm_clearance: rule ``palm`` requires every joint and link end at least this far
            outside the hand's palm solids (in, default 0) and every fingertip sphere
            outside them.
        thick_box: a promise (Python bool, default False) that every box this fitness sees
            has all half extents at least every sphere radius, as every preset does.  The
            sphere-area term then computes only the three faces near each centre (exact under
            the promise, faster on a CPU); a box that breaks it gets a NaN sphere area (so a
            NaN fitness, which the engine treats as infeasible) instead of a wrong one.  A
            box known at trace time (bound into the fitness rather than passed as a jit
            argument) is checked directly and needs no promise.  ``GraspProblem.search``
            sets it from the bound object.
    """

    sphere_radius: Any = 0.375
    max_penetration: Any = 0.05
    min_tip_separation: Any = None
    max_link_depth: Any = 1.0 / 32.0
    max_planes_per_sphere: Any = 3
    finger_roles: tuple[int, int, int] | None = None
    contact_gate: bool = True
    contact_depth: Any = 1.0 / 64.0
    palm_clearance: Any = 0.0
    thick_box: bool = False


def default_params(hand: Hand, **overrides) -> FitnessParams:
    """:class:`FitnessParams` for ``hand``: the virtual spheres of its fingertips' radii
    (``sphere_radius`` = ``hand.fingertip_radius``, a scalar or ``[F]``, in), the other
    parameters as :class:`FitnessParams`'s defaults (inches); ``overrides`` replace fields.
    For the Salisbury hand this equals ``FitnessParams()``."""
    r = np.asarray(hand.fingertip_radius, np.float64)
    radius = float(r) if r.ndim == 0 else np.asarray(r, np.float32)
    return FitnessParams(sphere_radius=radius)._replace(**overrides)


class GraspContext(NamedTuple):
    """Everything a fitness term or rule may use.

    Attributes:
        hand: the :class:`~jaxgrasp.hands.Hand`.
        kin: :class:`~jaxgrasp.kinematics.Kinematics` of the genome (hand frame).
        obj: the object (a :class:`~jaxgrasp.objects.GraspObject`, e.g. a
            :class:`~jaxgrasp.objects.Box`).
        params: :class:`FitnessParams`.
        geom: the object's query of the virtual spheres
            (:meth:`~jaxgrasp.objects.Box.sphere_query`); ``None``: computed on demand.
        parts: :class:`~jaxgrasp.kinematics.KinematicsParts`, the component form of
            ``kin``; ``None``: sliced from ``kin`` on demand (a ``kin`` changed by hand must
            come with ``parts=None``).
    """

    hand: Hand
    kin: Kinematics
    obj: Any
    params: FitnessParams
    geom: Any = None
    parts: KinematicsParts | None = None

    @property
    def box(self):
        """The object (the name of the box-only layout)."""
        return self.obj


def make_context(hand: Hand, q: jax.Array, obj: Box,
                 params: FitnessParams | None = None) -> GraspContext:
    """Forward kinematics of genome ``q [F, J]`` (rad) and the object's sphere query, once."""
    params = FitnessParams() if params is None else params
    parts = forward_kinematics_parts(hand, q)
    kin = kinematics_from_parts(hand, parts)
    geom = obj.sphere_query(parts.tips, parts.dirs, params.sphere_radius)
    return GraspContext(hand, kin, obj, params, geom, parts)


# ----------------------------------------------------------------------------- total


def resolve_terms(weights: Mapping[str, float] | None = None,
                  extra_terms: Mapping[str, Callable] | None = None):
    """Validated ``(weights, terms)`` dicts.

    ``weights=None`` means :data:`DEFAULT_WEIGHTS`; given weights are the full
    specification (built-in terms absent from it are dropped).  ``extra_terms`` adds or
    replaces terms (``name -> fn(ctx) -> scalar``); an extra term absent from ``weights``
    gets weight 1.

    Raises:
        ValueError: on a weight name that is no term (message lists valid names) or a
            non-finite weight; TypeError on a non-callable extra term.
    """
    terms = dict(TERMS)
    for name, fn in dict(extra_terms or {}).items():
        if not callable(fn):
            raise TypeError(f"extra term {name!r} must be callable(ctx) -> scalar")
        terms[name] = fn
    w = dict(DEFAULT_WEIGHTS if weights is None else weights)
    unknown = [k for k in w if k not in terms]
    if unknown:
        raise ValueError(f"unknown weight names {unknown}; valid names: {sorted(terms)}")
    for k, v in w.items():
        if not math.isfinite(float(v)):
            raise ValueError(f"weight {k!r} must be finite, got {v}")
    for name in dict(extra_terms or {}):
        w.setdefault(name, 1.0)
    return {k: float(v) for k, v in w.items()}, terms


def weighted_sum(ctx: GraspContext, weights: Mapping[str, float],
                 terms: Mapping[str, Callable] | None = None) -> jax.Array:
    """``sum_k w_k term_k(ctx)`` over the terms with non-zero weight (float32 scalar)."""
    terms = TERMS if terms is None else terms
    total = jnp.zeros((), dtype=ctx.kin.fingertips.dtype)
    for name, w in weights.items():
        if w != 0.0:
            total = total + w * jnp.asarray(terms[name](ctx), dtype=total.dtype)
    return total


def evaluate(q, hand: Hand, obj: Box, params: FitnessParams | None = None,
             weights: Mapping[str, float] | None = None,
             extra_terms: Mapping[str, Callable] | None = None,
             rules: Sequence[str] | None = None,
             extra_rules: Mapping[str, Callable] | None = None):
    """Total fitness, feasibility and the raw components of genome ``q [F, J]`` (rad).

    Returns ``(total, feasible, components)``; ``components`` maps every term (built-in and
    extra, weighted or not) to its raw value.  See :class:`jaxgrasp.problem.GraspProblem`
    for the engine-facing wrapper.
    """
    w, terms = resolve_terms(weights, extra_terms)
    ctx = make_context(hand, q, obj, params)
    components = {name: jnp.asarray(fn(ctx)) for name, fn in terms.items()}
    total = weighted_sum(ctx, w, {k: (lambda c, v=v: v) for k, v in components.items()})
    feasible, _ = feasibility(ctx, rules, extra_rules)
    return total, feasible, components
