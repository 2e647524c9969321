"""Objective presets: named weight dicts over the fitness terms (:data:`jaxgrasp.fitness.TERMS`).

An objective is the base of a :class:`~jaxgrasp.problem.GraspProblem`'s weights; single
weights are overridden on top of it (``GraspProblem(weights=...)``, the CLI's ``--weights``).
"""

from __future__ import annotations

import types
from collections.abc import Mapping

from jaxgrasp import fitness

__all__ = ["EPSILON_WEIGHT", "OBJECTIVES", "objective_weights"]

# Q1 is a small number (a fraction of one unit wrench) next to the paper's terms (inches^2,
# counts); this weight puts a force-closure grasp's typical Q1 on the scale of the other terms.
EPSILON_WEIGHT = 20.0

#: ``name -> {term: weight}``, read-only.
OBJECTIVES: Mapping[str, Mapping[str, float]] = types.MappingProxyType({
    # Fernandez & Walker's plain sum, the angle spread negated (jaxgrasp.fitness.DEFAULT_WEIGHTS).
    "paper": types.MappingProxyType(dict(fitness.DEFAULT_WEIGHTS)),
    "paper+epsilon": types.MappingProxyType({**fitness.DEFAULT_WEIGHTS,
                                             "epsilon": EPSILON_WEIGHT}),
    # The signed Ferrari-Canny Q1 alone.
    "epsilon": types.MappingProxyType({"epsilon": 1.0}),
    # Q1 for a force-closure wrench space, the sphere area for firm fingertip contact and a
    # penalty per contact plane, so that fingertips sit on faces rather than on edges and
    # corners (the paper rewards corners; in physics a corner contact slips off under a squeeze).
    "physical": types.MappingProxyType({"epsilon": 1.0, "sphere_area": 5.0,
                                        "contact_planes": -1.0}),
    # "physical" plus the squeeze's predicted object rotation (rad, penalised) and the
    # contacts' distance from face edges (in, rewarded): the two causes of failed holds.
    "hold": types.MappingProxyType({"epsilon": 1.0, "sphere_area": 5.0, "contact_planes": -1.0,
                                    "face_margin": 1.0, "squeeze_rotation": -2.0}),
})


def objective_weights(objective: str | Mapping[str, float] = "paper",
                      overrides: Mapping[str, float] | None = None) -> dict[str, float]:
    """The weight dict of ``objective`` with single weights replaced by ``overrides``.

    Args:
        objective: a name of :data:`OBJECTIVES`, or a weight dict (the full specification).
        overrides: ``term -> weight`` set on top (a weight of 0 drops a term).

    Raises:
        ValueError: on an unknown objective name (the message lists the valid ones).
    """
    if isinstance(objective, str):
        if objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {objective!r}; objectives: "
                             f"{', '.join(OBJECTIVES)}")
        objective = OBJECTIVES[objective]
    return {**dict(objective), **dict(overrides or {})}
