"""Contact forces that hold an object in equilibrium, and the servo targets that apply them.

A hold test's squeeze commands each finger's position servos past the grasp; where the finger
is blocked by the object it presses with ``stiffness * (target - angle)``. Pushing every
fingertip a fixed depth towards the object gives forces set by each finger's posture, which
rarely balance: the object slides or turns before any test force acts. Here the contact forces
come first: forces that balance (zero net force and torque on the object), lie well inside
the friction cones and press every contact; then each finger's targets are set so that its
servos apply them (``K Δq = Jᵀ f``).

Pure numpy/scipy (no JAX): it runs in the hold test's worker processes.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

__all__ = ["balanced_forces", "servo_step"]

_EDGES = 8  # friction pyramid edges per contact


def _tangents(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(n, t1)


def balanced_forces(points: np.ndarray, normals: np.ndarray, center: np.ndarray,
                    friction: float, total: float, friction_weight: float = 0.1
                    ) -> np.ndarray | None:
    """Contact forces ``[n, 3]`` on the object at ``points`` [n, 3] whose sum and torque
    about ``center`` [3] vanish, each inside the friction pyramid of coefficient
    ``friction`` about its inward normal (``normals`` [n, 3], unit, pointing into the
    object), with normal components summing to ``total`` (force units); ``None`` when no
    such forces press every contact.

    Among the balanced forces it takes those whose smallest normal component is largest
    (every contact presses), then, weighted by ``friction_weight``, those with the least
    friction (a squeeze held by normal forces does not slide): one small linear program.
    """
    points, normals = np.asarray(points, float), np.asarray(normals, float)
    n = len(points)
    if n < 2:
        return None
    r = points - np.asarray(center, float)
    scale = max(float(np.max(np.linalg.norm(r, axis=1))), 1e-9)  # torque rows in force units
    edges = np.zeros((n, _EDGES + 1, 3))
    for i in range(n):
        t1, t2 = _tangents(normals[i])
        edges[i, 0] = normals[i]
        for k in range(_EDGES):
            a = 2 * np.pi * k / _EDGES
            edges[i, k + 1] = normals[i] + friction * (np.cos(a) * t1 + np.sin(a) * t2)
    m = n * (_EDGES + 1)
    e = edges.reshape(m, 3)
    arm = np.repeat(r, _EDGES + 1, axis=0) / scale
    a_eq = np.zeros((7, m + 1))
    a_eq[:3, :m] = e.T
    a_eq[3:6, :m] = np.cross(arm, e).T
    a_eq[6, :m] = 1.0                      # every edge has unit normal component
    b_eq = np.array([0, 0, 0, 0, 0, 0, 1.0])
    a_ub = np.zeros((n, m + 1))            # smallest normal s <= each contact's normal
    for i in range(n):
        a_ub[i, i * (_EDGES + 1):(i + 1) * (_EDGES + 1)] = -1.0
    a_ub[:, m] = 1.0
    cost = np.zeros(m + 1)
    cost[m] = -1.0
    cost[:m] = friction_weight * (np.arange(m) % (_EDGES + 1) > 0) / n
    res = linprog(cost, A_ub=a_ub, b_ub=np.zeros(n), A_eq=a_eq, b_eq=b_eq,
                  bounds=[(0, None)] * (m + 1), method="highs")
    if res.status != 0 or res.x[m] <= 1e-3 / n:
        return None
    lam = res.x[:m].reshape(n, _EDGES + 1)
    return total * np.einsum("ik,ikd->id", lam, edges)


def servo_step(jacobian: np.ndarray, stiffness: np.ndarray, force: np.ndarray) -> np.ndarray:
    """Target step ``Δq`` [k] of a finger's ``k`` servoed coordinates that makes them push
    with ``force`` [3] at a contact point whose Jacobian is ``jacobian`` [3, k] (model
    units per rad): the torques ``Jᵀ f`` over the servo stiffness ``stiffness`` [k, k]
    (torque per rad; a least-squares solve where it is singular)."""
    tau = jacobian.T @ force
    return np.linalg.lstsq(stiffness, tau, rcond=None)[0]
