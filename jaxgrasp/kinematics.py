"""Forward kinematics of a :class:`~jaxgrasp.hands.Hand` (pure JAX, jit/vmap friendly).

Chain (per finger, all fingers at once), with ``rot(a, q)`` the Rodrigues rotation by ``q``
about the unit axis ``a``::

    R_{-1} = base_rotation,  p_{-1} = base_position
    p_j    = p_{j-1} + R_{j-1} @ joint_offsets[j]          (position of joint j)
    R_j    = R_{j-1} @ rot(joint_axes[j], q_j)             (orientation of link j)
    tip    = p_{J-1} + R_{J-1} @ tip_offset                (fingertip centre)

Link ``j`` is the capsule axis from ``p_j`` to ``p_{j+1}`` (the last one ends at the tip).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import tracing
from jaxgrasp.hands import Hand
from jaxgrasp.tracing import static_value

__all__ = [
    "Kinematics",
    "KinematicsParts",
    "forward_kinematics",
    "forward_kinematics_parts",
    "kinematics_from_parts",
    "parts_of",
    "axis_angle_matrix",
    "apply_couplings",
]


class Kinematics(NamedTuple):
    """Result of :func:`forward_kinematics`; hand frame, inches.

    Attributes:
        joint_positions: ``[F, J, 3]`` position of every joint.
        fingertips: ``[F, 3]`` fingertip centres.
        distal_directions: ``[F, 3]`` unit vector from the last joint to the fingertip centre.
        segment_starts: ``[F, J, 3]`` capsule axis start of link ``j`` (= joint ``j``).
        segment_ends: ``[F, J, 3]`` capsule axis end of link ``j`` (joint ``j + 1``, or the
            fingertip centre for ``j = J - 1``).
        link_rotations: ``[F, J, 3, 3]`` hand-from-link rotation of every link.
    """

    joint_positions: jax.Array
    fingertips: jax.Array
    distal_directions: jax.Array
    segment_starts: jax.Array
    segment_ends: jax.Array
    link_rotations: jax.Array


def axis_angle_matrix(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues rotation matrices ``[..., 3, 3]`` for unit ``axis [..., 3]``, ``angle [...]`` rad.

    ``R = I + sin(q) K + (1 - cos(q)) K^2`` with ``K`` the cross-product matrix of ``axis``.
    """
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack(
        [jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1),
         jnp.stack([-y, x, zero], -1)],
        axis=-2,
    )
    k2 = k @ k
    s = jnp.sin(angle)[..., None, None]
    c = jnp.cos(angle)[..., None, None]
    return jnp.eye(3, dtype=k.dtype) + s * k + (1.0 - c) * k2


def _is_const(x) -> bool:
    return isinstance(x, np.ndarray)


def _mul(a, b):
    """``a * b`` for [F]-vectors that may be numpy constants: exact 0 and +-1 fold away."""
    for u, v in ((a, b), (b, a)):
        if _is_const(u):
            if not u.any():
                return u if _is_const(v) else np.zeros(u.shape, u.dtype)
            if (u == 1).all():
                return v
            if (u == -1).all():
                return -v
    return a * b


def _add(a, b):
    if _is_const(a) and not a.any():
        return b
    if _is_const(b) and not b.any():
        return a
    return a + b


def _sum(terms):
    out = terms[0]
    for t in terms[1:]:
        out = _add(out, t)
    return out


class KinematicsParts(NamedTuple):
    """Component form of a :class:`Kinematics`: every vector a tuple ``(x, y, z)`` of ``[F]``
    arrays (or NumPy constants, for parts a concrete hand fixes), hand frame, in.

    Attributes:
        joints: ``J`` joint positions.
        tips: fingertip centres.
        dirs: unit distal directions (zero for a zero-length distal link).
        rotations: ``J`` hand-from-link rotations, each a 3 x 3 nested list.
    """

    joints: list
    tips: tuple
    dirs: tuple
    rotations: list


def apply_couplings(hand: Hand, q: jax.Array) -> jax.Array:
    """``[F, J]`` joint angles with the hand's couplings applied (``hand.info.couplings``):
    a coupled joint takes ``offset + scale * q[finger, source]``; ``q`` itself when none."""
    for c in hand.info.couplings:
        q = q.at[c.finger, c.joint].set(c.offset + c.scale * q[c.finger, c.source])
    return q


def forward_kinematics_parts(hand: Hand, q: jax.Array) -> KinematicsParts:
    """Forward kinematics in component form, vectorised over fingers.

    Every vector is a tuple of three ``[F]`` arrays and every rotation a 3 x 3 nested list
    of ``[F]`` arrays, so that under ``vmap`` all the arithmetic is elementwise (on
    XLA:CPU batched 3 x 3 dots and reductions over a trailing axis of 3 are slow).  The
    parts of a concrete hand stay numpy constants, and products with an exact 0 or +-1
    (identity base rotations, unit coordinate axes, zero offsets) are folded away.  A
    hand with couplings (:func:`apply_couplings`) sets its coupled joints first.
    """
    f, j_count = hand.lower.shape
    dtype = hand.joint_axes.dtype
    q = jnp.reshape(q, (f, j_count)).astype(dtype)
    if hand.info.couplings:
        q = apply_couplings(hand, q)

    def split(x, shape):
        c = static_value(x)
        if c is not None:
            c = np.asarray(c, dtype=dtype)
            return [c[(slice(None), *idx)] for idx in np.ndindex(*shape)]
        return [x[(slice(None), *idx)] for idx in np.ndindex(*shape)]

    def vec(x):
        return tuple(split(x, (3,)))

    axes = static_value(hand.joint_axes)
    sin, cos = tracing.store_once((jnp.sin(q), jnp.cos(q)), q[0, 0])
    r = split(hand.base_rotations, (3, 3))
    r = [r[0:3], r[3:6], r[6:9]]
    p = vec(hand.base_positions)
    joints, rotations = [], []

    def matvec(r, v):
        return tuple(_sum([_mul(r[i][k], v[k]) for k in range(3)]) for i in range(3))

    for j in range(j_count):
        off = vec(hand.joint_offsets[:, j])
        p = tuple(_add(p[i], d) for i, d in enumerate(matvec(r, off)))
        s, c = sin[:, j], cos[:, j]
        w = 1.0 - c
        if axes is not None:
            a = np.asarray(axes[:, j], dtype=dtype)
            x, y, z = a[:, 0], a[:, 1], a[:, 2]
        else:
            x, y, z = (hand.joint_axes[:, j, i] for i in range(3))
        zero = jnp.zeros_like(x) if axes is None else np.zeros_like(x)
        k = [[zero, -z, y], [z, zero, -x], [-y, x, zero]]
        k2 = [[_sum([_mul(k[i][m], k[m][n]) for m in range(3)]) for n in range(3)]
              for i in range(3)]
        one = np.ones(f, dtype)
        rot = [[_add(_add(one if i == n else np.zeros(f, dtype), _mul(s, k[i][n])),
                     _mul(w, k2[i][n])) for n in range(3)] for i in range(3)]
        r = [[_sum([_mul(r[i][m], rot[m][n]) for m in range(3)]) for n in range(3)]
             for i in range(3)]
        joints.append(p)
        rotations.append(r)
    tip = tuple(_add(p[i], d) for i, d in enumerate(matvec(r, vec(hand.tip_offset))))
    d = tuple(_add(tip[i], _mul(-np.ones(f, dtype), p[i])) for i in range(3))
    n2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    ok = n2 > 1e-30
    inv = 1.0 / jnp.sqrt(jnp.where(ok, n2, 1.0))
    dirs = tuple(jnp.where(ok, v * inv, 0.0) for v in d)
    return KinematicsParts(joints, tip, dirs, rotations)


def _stack3(v, f, dtype):
    return jnp.stack([jnp.broadcast_to(jnp.asarray(c, dtype), (f,)) for c in v], axis=-1)


def forward_kinematics(hand: Hand, q: jax.Array) -> Kinematics:
    """Joint positions, link segments, fingertips and distal directions for angles ``q``.

    Args:
        hand: the hand (``F`` fingers, ``J`` joints each).
        q: ``[F, J]`` joint angles, rad (a flat ``[F * J]`` vector is reshaped).

    Returns:
        :class:`Kinematics`, all in the hand frame, inches.  The joint loop is a static
        Python loop over ``J`` (vectorised over fingers), so it jits and vmaps.
    """
    return kinematics_from_parts(hand, forward_kinematics_parts(hand, q))


def kinematics_from_parts(hand: Hand, parts: KinematicsParts) -> Kinematics:
    """The :class:`Kinematics` arrays of a :class:`KinematicsParts`."""
    f = hand.lower.shape[0]
    dtype = hand.joint_axes.dtype
    joints = [_stack3(p, f, dtype) for p in parts.joints]
    tip = _stack3(parts.tips, f, dtype)
    joint_positions = jnp.stack(joints, axis=1)
    rotations = [jnp.stack([_stack3(row, f, dtype) for row in r], axis=-2)
                 for r in parts.rotations]
    return Kinematics(
        joint_positions=joint_positions,
        fingertips=tip,
        distal_directions=_stack3(parts.dirs, f, dtype),
        segment_starts=joint_positions,
        segment_ends=jnp.stack(joints[1:] + [tip], axis=1),
        link_rotations=jnp.stack(rotations, axis=1),
    )


def parts_of(kin: Kinematics) -> KinematicsParts:
    """Component form of any :class:`Kinematics` (slices of its arrays)."""
    j_count = kin.joint_positions.shape[-2]
    comp = lambda v: (v[..., 0], v[..., 1], v[..., 2])
    rot = lambda m: [[m[..., i, k] for k in range(3)] for i in range(3)]
    return KinematicsParts(
        joints=[comp(kin.joint_positions[..., j, :]) for j in range(j_count)],
        tips=comp(kin.fingertips),
        dirs=comp(kin.distal_directions),
        rotations=[rot(kin.link_rotations[..., j, :, :]) for j in range(j_count)],
    )
