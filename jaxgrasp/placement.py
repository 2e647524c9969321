"""Where to put an object that has no position given: in the middle of the hand's reach.

:func:`reach_center` is the centre of the fingertips' reachable workspace in front of the
palm: the mean fingertip position over joint vectors drawn uniformly within the joint limits
(a fixed seed, so the same hand always gets the same point), counting only the draws whose
fingertips all lie outside the palm solids.  :func:`place_object` puts an object's centre
there and, if the object then reaches into the palm, moves it away from the palm (along the
line from the finger bases' centroid to the reach centre) until it is clear.

Units: inches, hand frame.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxgrasp.hands import Hand, fingertip_radii
from jaxgrasp.kinematics import forward_kinematics

__all__ = ["palm_clearance", "reach_center", "place_object"]


def palm_clearance(hand: Hand, points) -> np.ndarray:
    """``[N]`` distance-like clearance of points ``[N, 3]`` (in) from the palm solids: the
    smallest over solids of the largest plane gap ``n . x - d`` (positive outside every solid,
    negative inside one); ``+inf`` for a hand without a palm."""
    planes = np.asarray(hand.palm_planes, np.float64)
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if planes.shape[0] == 0:
        return np.full(pts.shape[0], np.inf)
    gaps = np.einsum("pkc,nc->npk", planes[..., :3], pts) - planes[..., 3]   # [N, P, K]
    padded = np.all(planes[..., :3] == 0.0, axis=-1)                         # [P, K]
    gaps = np.where(padded, -np.inf, gaps)
    return np.min(np.max(gaps, axis=-1), axis=-1)


def reach_center(hand: Hand, num: int = 4096, seed: int = 0) -> np.ndarray:
    """``[3]`` the centre of the fingertips' reachable workspace in front of the palm (in).

    ``num`` joint vectors are drawn uniformly within the joint limits (NumPy generator of
    ``seed``); the result is the mean fingertip centre over the draws whose every fingertip
    sphere lies outside the palm solids (all draws when none does).
    """
    lo, hi = np.asarray(hand.lower, np.float64), np.asarray(hand.upper, np.float64)
    rng = np.random.default_rng(seed)
    q = lo + (hi - lo) * rng.random((num,) + lo.shape)
    tips = np.asarray(jax.jit(jax.vmap(lambda x: forward_kinematics(hand, x).fingertips))(
        q.astype(np.float32)), np.float64)                                  # [N, F, 3]
    radius = np.asarray(fingertip_radii(hand), np.float64)
    clear = palm_clearance(hand, tips.reshape(-1, 3)).reshape(tips.shape[:2]) >= radius
    keep = np.all(clear, axis=-1)
    chosen = tips[keep] if np.any(keep) else tips
    return chosen.reshape(-1, 3).mean(axis=0)


def place_object(hand: Hand, surface_points, clearance: float = 0.0, step: float = 0.05,
                 max_distance: float = 100.0) -> np.ndarray:
    """``[3]`` the position (in) for an object's centre: :func:`reach_center`, moved away from
    the palm until every one of ``surface_points`` clears the palm solids by ``clearance``.

    Args:
        hand: the hand.
        surface_points: ``[V, 3]`` points of the object's surface relative to its centre, in
            the hand frame's orientation (its vertices, rotated), in.
        clearance: the gap left between the object and the palm, in.
        step: the distance moved per try, in.
        max_distance: give up (ValueError) beyond this distance, in.
    """
    pts = np.asarray(surface_points, np.float64).reshape(-1, 3)
    centre = reach_center(hand)
    away = centre - np.asarray(hand.base_positions, np.float64).mean(axis=0)
    norm = np.linalg.norm(away)
    away = away / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])
    for t in np.arange(0.0, max_distance, step):
        position = centre + t * away
        if np.all(palm_clearance(hand, pts + position) >= clearance):
            return position
    raise ValueError("the object cannot be placed clear of the palm; give its position")
