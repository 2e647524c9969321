"""jaxgrasp: grasp synthesis for multi-fingered robot hands by evolutionary search, in JAX.

The public API is the list below (``__all__``); the modules hold the rest. The physics
names (MuJoCo, the ``physics`` extra) and the pictures (matplotlib) load on first use.
"""

__version__ = "0.1.0"

import importlib as _importlib

from jaxgrasp.evolve import (
    EvolutionState,
    GeneticSearch,
    History,
    RunResult,
    SearchConfig,
    load_state,
    run_batch,
    save_state,
)
from jaxgrasp.fitness import RULES, TERMS, FitnessParams, GraspContext
from jaxgrasp.hands import Hand, get_hand, make_hand, salisbury_hand
from jaxgrasp.kinematics import Kinematics, forward_kinematics
from jaxgrasp.metrics import (
    ContactModel,
    contacts_from_box,
    epsilon_quality,
    force_closure,
    grasp_isotropy_term,
    grasp_matrix,
    min_singular_value,
)
from jaxgrasp.object_kinds import describe_object, make_object
from jaxgrasp.objectives import OBJECTIVES, objective_weights
from jaxgrasp.objects import Box
from jaxgrasp.problem import GraspProblem
from jaxgrasp.search import (
    GraspSearch,
    archive_state,
    best_restart,
    candidate_grasps,
    physics_pick,
    restart_keys,
    restart_state,
    run_archived,
    run_restarts,
)
from jaxgrasp.shapes import Capsule, Cylinder, Ellipsoid, Sphere

# name -> (module, extra that provides its optional package, or None)
_LAZY = {
    "ValidationConfig": ("jaxgrasp.physics", "physics"),
    "ValidationResult": ("jaxgrasp.physics", "physics"),
    "validate_grasp": ("jaxgrasp.physics", "physics"),
    "validate_many": ("jaxgrasp.physics", "physics"),
    "validation_pool": ("jaxgrasp.physics", "physics"),
    "from_mjcf": ("jaxgrasp.mjcf", "physics"),
    "load_mesh": ("jaxgrasp.meshes", "mesh"),
    "plot_convergence": ("jaxgrasp.viz", None),
    "plot_grasp": ("jaxgrasp.viz", None),
}

__all__ = [
    # the grasp search
    "GraspProblem",
    "GraspSearch",
    "OBJECTIVES",
    "objective_weights",
    "FitnessParams",
    "GraspContext",
    "TERMS",
    "RULES",
    # restarts
    "restart_keys",
    "run_restarts",
    "best_restart",
    "restart_state",
    "physics_pick",
    # candidates
    "candidate_grasps",
    "archive_state",
    "run_archived",
    # the engine
    "GeneticSearch",
    "SearchConfig",
    "EvolutionState",
    "History",
    "RunResult",
    "run_batch",
    "save_state",
    "load_state",
    # hands, objects, kinematics
    "Hand",
    "make_hand",
    "salisbury_hand",
    "get_hand",
    "Box",
    "Sphere",
    "Cylinder",
    "Capsule",
    "Ellipsoid",
    "make_object",
    "describe_object",
    "Kinematics",
    "forward_kinematics",
    # grasp-quality metrics
    "ContactModel",
    "contacts_from_box",
    "epsilon_quality",
    "force_closure",
    "grasp_matrix",
    "grasp_isotropy_term",
    "min_singular_value",
    # physics (needs the physics extra) and pictures, imported on first use
    *_LAZY,
]


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'jaxgrasp' has no attribute {name!r}")
    module, extra = _LAZY[name]
    try:
        value = getattr(_importlib.import_module(module), name)
    except ModuleNotFoundError as e:
        if extra is None or not e.name or e.name.split(".")[0] == "jaxgrasp":
            raise
        raise ImportError(f"jaxgrasp.{name} needs {e.name}: pip install "
                          f"'jaxgrasp[{extra}]'") from None
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
