"""Robot hands as data: a :class:`Hand` is a pytree of arrays, not code.

Frames and conventions
----------------------
* Units: inches and radians.
* Hand frame: any; a hand declares its palm as convex solids (``palm_planes``) that no link
  may enter.  The Salisbury hand's palm is the half-space ``z <= 0`` (its fingers reach
  towards ``+z``).
* Kinematic tree: the fingers are serial chains branching off the palm (the root).
  Finger ``f`` is a chain of ``J`` revolute joints starting at its *base frame*
  (position ``base_positions[f]``, orientation ``base_rotations[f]``, hand-from-base).
  Joint ``j`` sits at ``joint_offsets[f, j]`` and turns about the unit axis
  ``joint_axes[f, j]``, both expressed in the frame of link ``j - 1`` (link ``-1`` is the
  base frame).  The fingertip centre is ``tip_offset[f]`` in the frame of the last link.
  See :func:`jaxgrasp.kinematics.forward_kinematics` for the chain formula.
* All fingers have the same number of joints ``J`` (arrays, not ragged lists, so that the
  fingers are one vectorised chain).  :func:`hand_from_fingers` pads a finger with fewer
  joints at its start with fixed joints (``lower == upper == 0``) placed at the first real
  joint, so the padded links have zero length and add no capsule.
* Links are capsules of radius ``link_radius[f, j]`` around the segment from joint ``j`` to
  joint ``j + 1`` (the last one ends at the fingertip centre); the fingertip of finger ``f``
  is a sphere of radius ``fingertip_radius[f]`` around the fingertip centre.  Either radius
  may be stored as a scalar shared by all (the Salisbury hand's are).
* Roles (:class:`FingerRoles`): which finger is the thumb and which are the opposing
  fingers.  The paper's layout rules and the default triangle use them; a hand without
  roles gets only the rules that need none.

Default hand: Salisbury (Stanford/JPL) hand
-------------------------------------------
Three identical digits (two fingers side by side and an opposing thumb), each
yaw -> proximal flexion -> distal flexion; the yaw axis is perpendicular to the two parallel
flexion axes (US patent 4,921,293, Ruoff & Salisbury).  The hand's link lengths, radii and
joint limits are not published; the values below are jaxgrasp's defaults, of the hand's
proportions (an index-finger-sized digit, the distal link 1/sqrt(2) of the proximal one):

==========================  ===========================  ==================================
quantity                    default                      note
==========================  ===========================  ==================================
proximal link               2.0 in                       yaw/proximal joint -> distal joint
distal link                 1.414 in                     distal joint -> fingertip centre
                                                         (= 2/sqrt(2), isotropy ratio)
fingertip radius            0.375 in                     rubber fingertip sphere
link radius                 0.3 in                       capsule radius of every link
finger 1 base (index 0)     (-1, +0.75, 0) in            flexes towards +x
finger 2 base (index 1)     (-1, -0.75, 0) in            flexes towards +x
thumb base (index 2)        (+1, 0, 0) in                flexes towards -x (base turned
                                                         180 deg about z)
yaw limits                  [-90 deg, +90 deg]           about the base z axis
proximal limits             [-90 deg, +90 deg]           about the link y axis
distal limits               [0 deg, 135 deg]             about the link y axis
==========================  ===========================  ==================================

Positive flexion turns the finger from ``+z`` towards its flexion direction (a rotation
about the local ``+y`` axis takes ``+z`` towards ``+x``).  With all joints at zero every
digit points straight up: finger 1's tip is at ``(-1, 0.75, 3.414)``.  The yaw and the
proximal joint share one point (the joint offset of the proximal joint is zero), so the
first capsule of every finger is a point at its base.  Roles: fingers 0 and 1, thumb 2.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "FingerRoles",
    "Coupling",
    "HandInfo",
    "Hand",
    "Finger",
    "make_hand",
    "hand_from_fingers",
    "salisbury_hand",
    "fingertip_radii",
    "link_radii",
    "face_sides",
    "box_section",
    "HANDS",
    "get_hand",
    "joint_mapping",
    "shadow_hand",
    "shadow_gym_hand",
    "shadow_model_path",
    "shadow_gym_model_path",
    "rot_z",
    "PALM_BELOW_Z0",
]


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class FingerRoles:
    """Declared roles of a hand's fingers (static: no arrays, kept by every ``tree_map``).

    Attributes:
        thumb: index of the thumb, or ``None`` (no thumb declared).
        fingers: indices of the fingers that oppose the thumb, in the paper's order
            (finger 1 first, then finger 2, ...); empty when none are declared.
    """

    thumb: int | None = None
    fingers: tuple[int, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "fingers", tuple(int(f) for f in self.fingers))
        if self.thumb is not None:
            object.__setattr__(self, "thumb", int(self.thumb))

    @property
    def triangle(self) -> tuple[int, int, int] | None:
        """``(finger 1, finger 2, thumb)`` of the paper's rules, or ``None`` when the roles do
        not declare a thumb and two fingers."""
        if self.thumb is None or len(self.fingers) < 2:
            return None
        return self.fingers[0], self.fingers[1], self.thumb


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class Coupling:
    """A joint that follows another joint of its finger (static).

    Joint ``joint`` of finger ``finger`` takes the angle ``offset + scale * q[finger, source]``
    (rad); its own genome entry is fixed at 0 (range ``[0, 0]``) and not searched.
    """

    finger: int
    joint: int
    source: int
    scale: float = 1.0
    offset: float = 0.0


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class HandInfo:
    """Where a hand comes from and how its arrays map onto its model (static, hashable).

    Attributes:
        name: the hand's name (``"salisbury"``, ``"shadow"``, a model file's stem).
        model_path: the MJCF file it was read from, or ``None`` (a hand built in code).
        root_body: the MJCF name of the body whose frame is the hand frame, or ``None``.
        joint_names: ``[F][J]`` the MJCF name of every joint of the arrays; ``None`` for a
            padding joint (see :func:`hand_from_fingers`).
        fingertip_names: ``[F]`` the name of each fingertip (its MJCF geom, site or body).
        couplings: joints that follow another joint (:class:`Coupling`).
        fixed_joints: ``(name, angle)`` of the model's hinge joints that are not searched
            (joints above the root body, fingers left out), held at that angle, rad.
        model_unit: metres per length unit of the model file (MJCF: 1.0); the hand's
            arrays are in inches whatever the model's unit.
        excluded_links: flat link pairs ``(u, v)`` (``u = f J + j``, ``u < v``) that the
            self-collision rule skips (bodies the model never lets collide).
        palm_exempt_links: flat links ``u = f J + j`` whose end the palm rule does not check
            (their bodies the model never lets collide with the palm).
        unreachable_pairs: ``(kind, i, k)`` self-collision pairs that no genome in
            ``[lower, upper]`` can bring together (:func:`jaxgrasp.reach.unreachable_pairs`,
            valid for the limits it was computed for); the self-collision rule skips them.
    """

    name: str = "custom"
    model_path: str | None = None
    root_body: str | None = None
    joint_names: tuple[tuple[str | None, ...], ...] = ()
    fingertip_names: tuple[str, ...] = ()
    couplings: tuple[Coupling, ...] = ()
    fixed_joints: tuple[tuple[str, float], ...] = ()
    model_unit: float = 1.0
    excluded_links: tuple[tuple[int, int], ...] = ()
    palm_exempt_links: tuple[int, ...] = ()
    unreachable_pairs: tuple[tuple[str, int, int], ...] = ()


#: ``palm_planes`` of a palm that is the half-space ``z <= 0`` of the hand frame.
PALM_BELOW_Z0 = np.array([[[0.0, 0.0, 1.0, 0.0]]])


class Hand(NamedTuple):
    """A hand of ``F`` fingers with ``J`` revolute joints each (a pytree of arrays).

    Attributes:
        base_positions: ``[F, 3]`` finger base origins, hand frame, in.
        base_rotations: ``[F, 3, 3]`` hand-from-finger-base rotations.
        joint_axes: ``[F, J, 3]`` unit axis of joint ``j`` in the frame of link ``j - 1``.
        joint_offsets: ``[F, J, 3]`` position of joint ``j`` in the frame of link ``j - 1``
            (link ``-1`` = the finger base frame), in.
        tip_offset: ``[F, 3]`` fingertip centre in the frame of link ``J - 1``, in.
        lower: ``[F, J]`` lower joint limits, rad.
        upper: ``[F, J]`` upper joint limits, rad.
        link_radius: ``[F, J]`` or ``[]`` (shared) capsule radius of each link, in.
        fingertip_radius: ``[F]`` or ``[]`` (shared) fingertip sphere radius, in.
        palm_planes: ``[P, K, 4]`` the palm as ``P`` convex solids, each the intersection of
            ``K`` half-spaces ``n . x <= d`` (rows ``(n_x, n_y, n_z, d)``, ``n`` the unit
            outward normal, hand frame, in); ``P = 0``: no palm.  A padded row
            ``(0, 0, 0, -1)`` never bounds a solid.
        link_sides: ``None`` or ``[F, J, S, 2, 3]``: up to ``S`` more capsules per link
            (their axes' two ends in the frame of link ``j``, relative to joint ``j``, in),
            for a link that its axis capsule does not fill out (a box link: two side
            capsules reaching its wide side faces and four thin ones along its long
            edges).  A side whose ends are both zero is none.  Only the object-penetration
            rule reads them.
        link_side_radius: ``None`` or ``[F, J, S]`` the radius of each side capsule, in.
        roles: :class:`FingerRoles` (static).
        info: :class:`HandInfo` (static): the model the hand comes from, joint names and
            couplings.
    """

    base_positions: jax.Array
    base_rotations: jax.Array
    joint_axes: jax.Array
    joint_offsets: jax.Array
    tip_offset: jax.Array
    lower: jax.Array
    upper: jax.Array
    link_radius: jax.Array
    fingertip_radius: jax.Array
    palm_planes: Any = np.zeros((0, 1, 4))
    roles: FingerRoles = FingerRoles()
    info: HandInfo = HandInfo()
    link_sides: Any = None
    link_side_radius: Any = None

    @property
    def num_fingers(self) -> int:
        """``F``, the number of fingers."""
        return self.lower.shape[-2]

    @property
    def num_joints(self) -> int:
        """``J``, the number of joints per finger."""
        return self.lower.shape[-1]


def fingertip_radii(hand: Hand) -> jax.Array:
    """``[F]`` fingertip radius of every finger, in."""
    r = jnp.asarray(hand.fingertip_radius)
    return jnp.broadcast_to(r, r.shape[:-1] + (hand.num_fingers,)) if r.ndim == 0 else r


def link_radii(hand: Hand) -> jax.Array:
    """``[F, J]`` capsule radius of every link, in."""
    r = jnp.asarray(hand.link_radius)
    return jnp.broadcast_to(r, hand.lower.shape) if r.ndim == 0 else r


def face_sides(link_sides, link_side_radius, link_radius) -> np.ndarray:
    """``[F, J, S]`` bool: the sides (``Hand.link_sides``, NumPy values) that stand for a link
    in the self-collision rule, those at least half as thick as its axis capsule (``link_radius``
    scalar or ``[F, J]``): a box link's two face capsules, which mark the link as a box link
    (the rule checks its box, :func:`box_section`, read from the thin edge capsules; where
    those are no box's, the hull of the two face capsules)."""
    sides, radii = np.asarray(link_sides), np.asarray(link_side_radius)
    rl = np.broadcast_to(np.asarray(link_radius), sides.shape[:2])
    return np.any(sides != 0, axis=(3, 4)) & (radii >= 0.5 * rl[..., None])


def box_section(link_sides, link_side_radius, used) -> tuple[np.ndarray, ...] | None:
    """The box that one link's side capsules stand for (:func:`jaxgrasp.mjcf` makes them from
    a box geom), or ``None`` when they are no box's: ``(a, b, u, v)`` in the link frame
    (NumPy), the box's centre segment ``a -> b`` and the half-axes ``u``, ``v`` of its
    cross-section, so that its long edges run from ``a ± u ± v`` to ``b ± u ± v``.

    Args:
        link_sides: ``[S, 2, 3]`` the link's side capsule axes; link_side_radius: ``[S]``;
        used: ``[S]`` bool, its face sides (:func:`face_sides`).

    The box is read from the four thin sides (the edge capsules, radius ``rho``, inset by
    ``rho`` on both faces): their axes are the box's edges moved ``rho`` inwards along both
    half-axes.
    """
    sides, radii = np.asarray(link_sides, np.float64), np.asarray(link_side_radius, np.float64)
    thin = [k for k in range(len(sides)) if np.any(sides[k]) and not used[k]]
    if len(thin) != 4 or np.ptp(radii[thin]) > 1e-9 * max(radii[thin].max(), 1e-12):
        return None
    rho = float(radii[thin[0]])
    a, b = sides[thin, 0].mean(0), sides[thin, 1].mean(0)
    o = sides[thin, 0] - a
    scale = max(np.abs(o).max(), rho, 1e-12)
    if not np.allclose(sides[thin, 1] - sides[thin, 0], b - a, atol=1e-6 * scale):
        return None  # not four parallel edges of one length
    k = next((i for i in range(1, 4) if np.linalg.norm(o[i] + o[0]) > 1e-6 * scale), None)
    if k is None:
        return None
    u, v = 0.5 * (o[0] + o[k]), 0.5 * (o[0] - o[k])
    corners = [s1 * u + s2 * v for s1 in (1, -1) for s2 in (1, -1)]
    if (min(np.linalg.norm(u), np.linalg.norm(v)) <= 1e-9 * scale
            or abs(u @ v) > 1e-6 * scale * scale
            or not all(min(np.linalg.norm(x - c) for c in corners) <= 1e-6 * scale for x in o)):
        return None  # not the corners of a rectangle
    return (a, b, u * (1.0 + rho / np.linalg.norm(u)), v * (1.0 + rho / np.linalg.norm(v)))


def rot_z(angle: float) -> np.ndarray:
    """``[3, 3]`` rotation by ``angle`` (rad) about ``+z`` (float64 numpy)."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    m[np.abs(m) < 1e-15] = 0.0  # exact zeros for multiples of pi/2
    return m


def make_hand(
    base_positions,
    base_rotations,
    joint_axes,
    joint_offsets,
    tip_offset,
    lower,
    upper,
    link_radius,
    fingertip_radius,
    palm_planes=None,
    roles: FingerRoles | None = None,
    dtype=jnp.float32,
    info: HandInfo | None = None,
    link_sides=None,
    link_side_radius=None,
) -> Hand:
    """Build and validate a :class:`Hand` from array-likes (general constructor).

    Axes are normalised to unit length; shapes are checked (``F`` fingers, ``J`` joints):
    ``base_positions [F, 3]``, ``base_rotations [F, 3, 3]`` (orthonormal),
    ``joint_axes [F, J, 3]`` (non-zero), ``joint_offsets [F, J, 3]``, ``tip_offset [F, 3]``,
    ``lower, upper [F, J]`` (``lower <= upper``), ``link_radius`` ``[]`` or ``[F, J]`` and
    ``fingertip_radius`` ``[]`` or ``[F]`` (``>= 0``; a scalar stays a scalar),
    ``palm_planes [P, K, 4]`` (default none; normals normalised), ``roles`` valid finger
    indices (default none declared), ``link_sides [F, J, S, 2, 3]`` with
    ``link_side_radius [F, J, S]`` (``>= 0``; default none).

    Raises:
        ValueError: on a bad shape, a zero axis, a non-orthonormal base rotation, a
            non-finite value, ``lower > upper``, a negative radius, a zero palm normal or a
            role index out of range.
    """
    bp = np.asarray(base_positions, dtype=np.float64)
    br = np.asarray(base_rotations, dtype=np.float64)
    ax = np.asarray(joint_axes, dtype=np.float64)
    off = np.asarray(joint_offsets, dtype=np.float64)
    tip = np.asarray(tip_offset, dtype=np.float64)
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    lr = np.asarray(link_radius, dtype=np.float64)
    fr = np.asarray(fingertip_radius, dtype=np.float64)
    palm = np.zeros((0, 1, 4)) if palm_planes is None else np.asarray(palm_planes, np.float64)
    sides = None if link_sides is None else np.asarray(link_sides, np.float64)
    side_r = None if sides is None else np.asarray(link_side_radius, np.float64)
    roles = FingerRoles() if roles is None else roles
    if lo.ndim != 2:
        raise ValueError(f"lower must have shape [F, J], got {lo.shape}")
    f, j = lo.shape
    expected = {
        "base_positions": (bp, (f, 3)),
        "base_rotations": (br, (f, 3, 3)),
        "joint_axes": (ax, (f, j, 3)),
        "joint_offsets": (off, (f, j, 3)),
        "tip_offset": (tip, (f, 3)),
        "upper": (hi, (f, j)),
        "link_radius": (lr, () if lr.ndim == 0 else (f, j)),
        "fingertip_radius": (fr, () if fr.ndim == 0 else (f,)),
    }
    for name, (arr, shape) in expected.items():
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape} (F={f}, J={j}), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite")
    if not np.all(np.isfinite(lo)):
        raise ValueError("lower must be finite")
    if np.any(lo > hi):
        raise ValueError("joint limits must satisfy lower <= upper")
    norms = np.linalg.norm(ax, axis=-1)
    if np.any(norms < 1e-12):
        raise ValueError("joint_axes must be non-zero vectors")
    ax = ax / norms[..., None]
    err = np.abs(np.einsum("fji,fjk->fik", br, br) - np.eye(3)).max() if f else 0.0
    if err > 1e-5:
        raise ValueError("base_rotations must be orthonormal rotation matrices")
    if np.any(lr < 0) or np.any(fr < 0):
        raise ValueError("link_radius and fingertip_radius must be >= 0")
    if sides is not None and (sides.ndim != 5 or sides.shape[:2] != (f, j)
                              or sides.shape[3:] != (2, 3) or not np.all(np.isfinite(sides))):
        raise ValueError(f"link_sides must be finite with shape [F, J, S, 2, 3] (F={f}, "
                         f"J={j}), got {sides.shape}")
    if sides is not None and (side_r.shape != sides.shape[:3] or not np.all(side_r >= 0)):
        raise ValueError(f"link_side_radius must be >= 0 with shape {sides.shape[:3]} "
                         f"[F, J, S], got {side_r.shape}")
    if palm.ndim != 3 or palm.shape[-1] != 4 or not np.all(np.isfinite(palm)):
        raise ValueError(f"palm_planes must be finite with shape [P, K, 4], got {palm.shape}")
    pn = np.linalg.norm(palm[..., :3], axis=-1)
    padded = (pn == 0.0) & (palm[..., 3] < 0.0)
    if np.any((pn < 1e-12) & ~padded):
        raise ValueError("palm_planes need non-zero normals (padding rows are (0, 0, 0, -1))")
    palm = np.where(padded[..., None], palm, palm / np.where(padded, 1.0, pn)[..., None])
    if not isinstance(roles, FingerRoles):
        raise ValueError(f"roles must be a FingerRoles, got {roles!r}")
    declared = list(roles.fingers) + ([] if roles.thumb is None else [roles.thumb])
    if any(not 0 <= i < f for i in declared) or len(set(declared)) != len(declared):
        raise ValueError(f"roles must name distinct fingers in 0..{f - 1}, got {roles}")
    cast = lambda a: jnp.asarray(a, dtype=dtype)
    return Hand(
        base_positions=cast(bp),
        base_rotations=cast(br),
        joint_axes=cast(ax),
        joint_offsets=cast(off),
        tip_offset=cast(tip),
        lower=cast(lo),
        upper=cast(hi),
        link_radius=cast(lr),
        fingertip_radius=cast(fr),
        palm_planes=cast(palm),
        roles=roles,
        info=HandInfo() if info is None else info,
        link_sides=None if sides is None or sides.shape[2] == 0 else cast(sides),
        link_side_radius=None if sides is None or sides.shape[2] == 0 else cast(side_r),
    )


class Finger(NamedTuple):
    """One finger of :func:`hand_from_fingers`: a chain of ``n`` revolute joints (any ``n``).

    Attributes:
        base_position: ``[3]`` base origin, hand frame, in.
        joint_axes: ``[n, 3]`` joint axes (frame of the previous link).
        joint_offsets: ``[n, 3]`` joint positions (frame of the previous link), in.
        tip_offset: ``[3]`` fingertip centre in the frame of the last link, in.
        lower: ``[n]`` lower limits, rad.
        upper: ``[n]`` upper limits, rad.
        link_radius: ``[]`` or ``[n]`` capsule radii, in.
        fingertip_radius: ``[]`` fingertip radius, in.
        base_rotation: ``[3, 3]`` hand-from-base rotation (default identity).
        link_sides: ``None`` or ``[n, S, 2, 3]`` side capsule axes per link (see
            :class:`Hand`), in.
        link_side_radius: ``[n, S]`` their radii, in.
    """

    base_position: Any
    joint_axes: Any
    joint_offsets: Any
    tip_offset: Any
    lower: Any
    upper: Any
    link_radius: Any
    fingertip_radius: Any
    base_rotation: Any = np.eye(3)
    link_sides: Any = None
    link_side_radius: Any = None


def hand_from_fingers(fingers: Sequence[Finger], palm_planes=None,
                      roles: FingerRoles | None = None, dtype=jnp.float32) -> Hand:
    """A :class:`Hand` from fingers with any number of joints each.

    Fingers with fewer than ``J = max n`` joints are padded at their start with fixed joints
    (range ``[0, 0]``, axis ``+z``): the first padded joint takes the finger's first joint
    offset and the real first joint gets a zero offset, so the chain, its fingertip and its
    capsules are unchanged (the padded links have zero length).  Their genome entries stay 0.

    Raises:
        ValueError: as :func:`make_hand`, or for an empty list or a finger without joints.
    """
    if not fingers:
        raise ValueError("a hand needs at least one finger")
    arrays = []
    for i, fg in enumerate(fingers):
        ax = np.asarray(fg.joint_axes, np.float64).reshape(-1, 3)
        off = np.asarray(fg.joint_offsets, np.float64).reshape(-1, 3)
        n = ax.shape[0]
        if n == 0:
            raise ValueError(f"finger {i} has no joints")
        lr = np.broadcast_to(np.asarray(fg.link_radius, np.float64), (n,))
        arrays.append((ax, off, np.asarray(fg.lower, np.float64).reshape(n),
                       np.asarray(fg.upper, np.float64).reshape(n), lr))
    j_max = max(a[0].shape[0] for a in arrays)
    side_arrays = [None if fg.link_sides is None else
                   (np.asarray(fg.link_sides, np.float64).reshape(len(a[0]), -1, 2, 3),
                    np.asarray(fg.link_side_radius, np.float64).reshape(len(a[0]), -1))
                   for fg, a in zip(fingers, arrays, strict=True)]
    s_max = max([0] + [s[0].shape[1] for s in side_arrays if s is not None])
    axes, offsets, lows, highs, radii, sides, side_r = [], [], [], [], [], [], []
    for (ax, off, lo, hi, lr), sd in zip(arrays, side_arrays, strict=True):
        n = ax.shape[0]
        sd, sr = (np.zeros((n, 0, 2, 3)), np.zeros((n, 0))) if sd is None else sd
        sd = np.concatenate([sd, np.zeros((n, s_max - sd.shape[1], 2, 3))], axis=1)
        sr = np.concatenate([sr, np.zeros((n, s_max - sr.shape[1]))], axis=1)
        pad = j_max - n
        if pad:
            first = off[:1]
            off = np.concatenate([first, np.zeros((pad - 1, 3)), np.zeros((1, 3)), off[1:]])
            ax = np.concatenate([np.tile([[0.0, 0.0, 1.0]], (pad, 1)), ax])
            lo = np.concatenate([np.zeros(pad), lo])
            hi = np.concatenate([np.zeros(pad), hi])
            lr = np.concatenate([np.full(pad, lr[0]), lr])
            sd = np.concatenate([np.zeros((pad, s_max, 2, 3)), sd])
            sr = np.concatenate([np.zeros((pad, s_max)), sr])
        axes.append(ax)
        offsets.append(off)
        lows.append(lo)
        highs.append(hi)
        radii.append(lr)
        sides.append(sd)
        side_r.append(sr)
    return make_hand(
        base_positions=[fg.base_position for fg in fingers],
        base_rotations=[fg.base_rotation for fg in fingers],
        joint_axes=axes, joint_offsets=offsets,
        tip_offset=[fg.tip_offset for fg in fingers],
        lower=lows, upper=highs, link_radius=radii,
        fingertip_radius=[float(np.asarray(fg.fingertip_radius)) for fg in fingers],
        palm_planes=palm_planes, roles=roles, dtype=dtype,
        link_sides=sides if s_max else None, link_side_radius=side_r if s_max else None)


def salisbury_hand(
    proximal_length: float = 2.0,
    distal_length: float = 1.414,
    fingertip_radius: float = 0.375,
    link_radius: float = 0.3,
    finger_spacing: float = 1.5,
    finger_base_x: float = -1.0,
    thumb_base_x: float = 1.0,
    yaw_limits: tuple[float, float] = (-np.pi / 2, np.pi / 2),
    proximal_limits: tuple[float, float] = (-np.pi / 2, np.pi / 2),
    distal_limits: tuple[float, float] = (0.0, np.deg2rad(135.0)),
) -> Hand:
    """The Salisbury-style 3-finger hand (defaults in the module docstring), ``F = J = 3``.

    Finger order: 0 = finger 1 at ``(finger_base_x, +finger_spacing/2, 0)``,
    1 = finger 2 at ``(finger_base_x, -finger_spacing/2, 0)``, both flexing towards ``+x``;
    2 = thumb at ``(thumb_base_x, 0, 0)`` flexing towards ``-x``.  Joint order per finger:
    yaw (about the base ``z``), proximal and distal flexion (about the link ``y``).
    The palm is the half-space ``z <= 0``.  All lengths in inches, limits in radians.
    """
    half = finger_spacing / 2.0
    base_positions = [[finger_base_x, half, 0.0], [finger_base_x, -half, 0.0],
                      [thumb_base_x, 0.0, 0.0]]
    base_rotations = [np.eye(3), np.eye(3), rot_z(np.pi)]
    finger_axes = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]
    finger_offsets = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, proximal_length]]
    limits_lo = [yaw_limits[0], proximal_limits[0], distal_limits[0]]
    limits_hi = [yaw_limits[1], proximal_limits[1], distal_limits[1]]
    return make_hand(
        base_positions=base_positions,
        base_rotations=base_rotations,
        joint_axes=[finger_axes] * 3,
        joint_offsets=[finger_offsets] * 3,
        tip_offset=[[0.0, 0.0, distal_length]] * 3,
        lower=[limits_lo] * 3,
        upper=[limits_hi] * 3,
        link_radius=link_radius,
        fingertip_radius=fingertip_radius,
        palm_planes=PALM_BELOW_Z0,
        roles=FingerRoles(thumb=2, fingers=(0, 1)),
        info=HandInfo(name="salisbury",
                      joint_names=tuple(tuple(f"{finger}_{joint}" for joint in
                                              ("yaw", "proximal", "distal"))
                                        for finger in ("finger1", "finger2", "thumb")),
                      fingertip_names=("finger1_tip", "finger2_tip", "thumb_tip")),
    )


def _mjcf_hand(path: str, fingertips=None, name: str | None = None) -> Hand:
    """:func:`jaxgrasp.mjcf.from_mjcf` of ``path``, read once per process while the file is
    unchanged (a run asks for its hand several times; a Hand is immutable)."""
    import os

    try:
        stat = os.stat(path)
        key = (os.path.realpath(path), stat.st_mtime_ns, stat.st_size)
    except OSError:
        key = (path, None, None)  # from_mjcf says what is wrong with it
    hand, said = _mjcf_hand_cached(key, path,
                                   None if fingertips is None else tuple(fingertips), name)
    for w in said:  # what reading the model warned, every time it is asked for
        warnings.warn(w.message, w.category, stacklevel=3)
    return hand


@functools.lru_cache(maxsize=8)
def _mjcf_hand_cached(key, path, fingertips, name):
    del key  # only the cache's: the file's identity and version
    try:
        from jaxgrasp.mjcf import from_mjcf
    except ModuleNotFoundError as e:
        if e.name and e.name.split(".")[0] == "mujoco":
            raise ValueError("MJCF hands need mujoco: pip install 'jaxgrasp[physics]'") from None
        raise
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        hand = from_mjcf(path, None if fingertips is None else list(fingertips), name=name)
    return hand, tuple(said)


def shadow_model_path() -> str:
    """The Shadow hand MJCF that ships with ``mujoco-mjx`` (its test data).

    Raises:
        ValueError: when mujoco (with mjx) is not installed.
    """
    import importlib.util
    import os

    try:
        spec = importlib.util.find_spec("mujoco.mjx")
    except ModuleNotFoundError:
        spec = None
    if spec is None or spec.origin is None:
        raise ValueError("the Shadow hand needs mujoco-mjx: pip install 'jaxgrasp[physics]'")
    return os.path.join(os.path.dirname(spec.origin), "test_data", "shadow_hand",
                        "right_hand.xml")


def shadow_gym_model_path() -> str:
    """The Shadow hand MJCF of ``gymnasium-robotics`` (its hand-reach scene).

    Raises:
        ValueError: when gymnasium-robotics is not installed.
    """
    import importlib.util
    import os

    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or spec.origin is None:
        raise ValueError("the gymnasium Shadow hand needs gymnasium-robotics: "
                         "pip install gymnasium-robotics")
    return os.path.join(os.path.dirname(spec.origin), "envs", "assets", "hand", "reach.xml")


def shadow_hand(fingertips=None) -> Hand:
    """The Shadow hand of ``mujoco-mjx``'s test data (:func:`jaxgrasp.mjcf.from_mjcf`), F = J = 5
    (the wrist held fixed).  ``fingertips``: a subset, as for ``from_mjcf``."""
    return _mjcf_hand(shadow_model_path(), fingertips, name="shadow")


def shadow_gym_hand(fingertips=None) -> Hand:
    """The Shadow hand of ``gymnasium-robotics`` (:func:`jaxgrasp.mjcf.from_mjcf`)."""
    return _mjcf_hand(shadow_gym_model_path(), fingertips, name="shadow-gym")


#: Hand factories by name; :func:`get_hand` also takes any path ending in ``.xml``.
HANDS: dict[str, Callable[..., Hand]] = {
    "salisbury": salisbury_hand,
    "shadow": shadow_hand,
    "shadow-gym": shadow_gym_hand,
}


def get_hand(name: str, fingertips: Sequence[str] | None = None) -> Hand:
    """The hand registered in :data:`HANDS` under ``name``, or the MJCF file ``name`` (a path
    ending in ``.xml``, read by :func:`jaxgrasp.mjcf.from_mjcf`).

    Args:
        name: a key of :data:`HANDS` or an MJCF path.
        fingertips: for an MJCF hand, the fingertips to keep (geom, site or body names).

    Raises:
        ValueError: for an unknown name (the message lists the known names), fingertips for a
            hand built in code, a missing package, or a bad model (one sentence).
    """
    if str(name).lower().endswith(".xml"):
        return _mjcf_hand(str(name), fingertips)
    try:
        factory = HANDS[name]
    except KeyError:
        raise ValueError(f"unknown hand {name!r}; known hands: {sorted(HANDS)} or a path "
                         "to an MJCF file (.xml)") from None
    if fingertips is None:
        return factory()
    if factory is salisbury_hand:
        raise ValueError("fingertips can only be chosen for a hand read from MJCF")
    return factory(fingertips=fingertips)


def joint_mapping(hand: Hand, q) -> dict[str, float]:
    """Every named joint of the hand -> its angle (rad) for genome ``q [F, J]``: the searched
    joints, the coupled ones as their coupling sets them, and the held ones
    (``info.fixed_joints``).  A hand read from MJCF: :func:`jaxgrasp.mjcf.joint_mapping` (its
    hinge and held slide joints, by their MJCF names)."""
    if hand.info.model_path:
        from jaxgrasp.mjcf import joint_mapping as model_mapping

        return model_mapping(hand, q)
    q = np.asarray(q, np.float64).reshape(hand.lower.shape)
    out = {n: float(v) for n, v in hand.info.fixed_joints}
    for f, names in enumerate(hand.info.joint_names):
        for j, name in enumerate(names):
            if name is not None:
                out[name] = float(q[f, j])
    for c in hand.info.couplings:
        name = hand.info.joint_names[c.finger][c.joint]
        if name is not None:
            out[name] = float(c.offset + c.scale * q[c.finger, c.source])
    return out
