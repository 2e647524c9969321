"""Feasibility rules (paper 4.6: "configurations with an intersection are deleted").

Each rule is ``rule(ctx: GraspContext) -> bool scalar``, True when the grasp SATISFIES it.
The rules that need no declared roles apply to any hand: fingertip spacing, self-collision
of the link capsules, fingertip and link penetration into the object (through the object
interface) and the palm (the hand's declared palm solids).  The paper's layout rules
(finger order, thumb opposition) read the hand's declared finger roles and are satisfied
trivially (not applicable) for a hand that declares none.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.geometry import (
    comps,
    dot_c,
    point_segment_distance2_c,
    safe_normalize,
    segment_closest_c,
    segment_distance2_c,
)
from jaxgrasp.hands import Hand, box_section, face_sides
from jaxgrasp.terms import kin_parts, sphere_query
from jaxgrasp.tracing import static_value

if TYPE_CHECKING:
    from jaxgrasp.fitness import GraspContext

__all__ = [
    "rule_fingertip_separation",
    "rule_finger_order",
    "rule_thumb_opposition",
    "rule_link_collision",
    "rule_fingertip_penetration",
    "rule_link_penetration",
    "rule_palm",
    "layout_roles",
    "collision_pairs",
    "covered_tips",
    "RULES",
    "DEFAULT_RULES",
    "feasibility",
]


def _tips(ctx: GraspContext):
    return kin_parts(ctx).tips


def _segments(ctx: GraspContext):
    """``(starts, ends)``: per joint ``j`` the components ``(x, y, z)`` of ``[F]`` arrays."""
    if ctx.parts is not None:
        p = ctx.parts
        return p.joints, p.joints[1:] + [p.tips]
    kin = ctx.kin
    j_count = kin.segment_starts.shape[-2]
    return ([comps(kin.segment_starts[..., j, :]) for j in range(j_count)],
            [comps(kin.segment_ends[..., j, :]) for j in range(j_count)])


def _link_radius(hand: Hand, f=None, j=None):
    """The link radius: the shared scalar, or link ``(f, j)``'s (``f`` may be a slice).

    A radius known at trace time is indexed in NumPy, so that it stays known (the link rules
    choose their exact path from it).
    """
    r = hand.link_radius
    known = static_value(r)
    r = r if known is None else known
    return r if np.ndim(r) == 0 else r[f, j]


def _tip_radius(hand: Hand, f=None):
    r = hand.fingertip_radius
    return r if jnp.ndim(r) == 0 or f is None else r[f]


def layout_roles(ctx: GraspContext) -> tuple[int, int, int] | None:
    """``(finger 1, finger 2, thumb)`` of the layout rules: ``params.finger_roles`` when given,
    else the hand's declared roles, else ``None`` (the layout rules do not apply)."""
    if ctx.params.finger_roles is not None:
        return tuple(ctx.params.finger_roles)
    return ctx.hand.roles.triangle


def rule_fingertip_separation(ctx: GraspContext) -> jax.Array:
    """Paper rule 1: every pair of fingertip centres is at least ``min_tip_separation`` apart.

    ``min_tip_separation`` defaults to the sum of the two fingertip radii (fingertip spheres
    do not overlap); the paper says "twice the sphere radius".
    """
    sep = ctx.params.min_tip_separation
    rt = ctx.hand.fingertip_radius
    t = _tips(ctx)
    n = t[0].shape[-1]
    ok = jnp.asarray(True)
    for a in range(n):
        for b in range(a + 1, n):
            if sep is not None:
                need = sep
            elif jnp.ndim(rt) == 0:
                need = 2.0 * rt
            else:
                need = rt[a] + rt[b]
            diff = tuple(v[..., a] - v[..., b] for v in t)
            ok = ok & (dot_c(diff, diff) >= jnp.square(need))
    return ok


def rule_finger_order(ctx: GraspContext) -> jax.Array:
    """Paper rule 2: finger 2 must not be "to the right of" finger 1 (crossed fingers).

    With ``side = unit(base_f1 - base_f2)`` (``+y`` for the Salisbury hand) the rule fails
    when ``(tip_f2 - tip_f1) · side > 0`` (Salisbury: ``tip2.y > tip1.y``).  Satisfied when
    the hand declares no roles.
    """
    roles = layout_roles(ctx)
    if roles is None:
        return jnp.asarray(True)
    f1, f2, _ = roles
    b = ctx.hand.base_positions
    side = safe_normalize(b[f1] - b[f2])
    t = _tips(ctx)
    return dot_c([v[..., f2] - v[..., f1] for v in t], comps(side)) <= 0.0


def rule_thumb_opposition(ctx: GraspContext) -> jax.Array:
    """Paper rule 3: neither finger 1 nor finger 2 may be "in front of" the thumb.

    With ``fwd = unit(base_thumb - (base_f1 + base_f2)/2)`` (``+x`` for Salisbury) the rule
    fails when ``(tip_f - tip_thumb) · fwd > 0`` for ``f`` in {finger 1, finger 2}
    (Salisbury: a finger tip's ``x`` exceeds the thumb tip's ``x``).  Satisfied when the
    hand declares no roles.
    """
    roles = layout_roles(ctx)
    if roles is None:
        return jnp.asarray(True)
    f1, f2, th = roles
    b = ctx.hand.base_positions
    fwd = comps(safe_normalize(b[th] - 0.5 * (b[f1] + b[f2])))
    t = _tips(ctx)
    return ((dot_c([v[..., f1] - v[..., th] for v in t], fwd) <= 0.0)
            & (dot_c([v[..., f2] - v[..., th] for v in t], fwd) <= 0.0))


def static_link_lengths(hand: Hand):
    """``[F, J]`` NumPy link lengths if the hand is concrete (they do not depend on ``q``),
    else ``None``."""
    off, tip = static_value(hand.joint_offsets), static_value(hand.tip_offset)
    if off is None or tip is None:
        return None
    return np.linalg.norm(np.concatenate([off[:, 1:], tip[:, None]], axis=1), axis=-1)


def collision_pairs(num_fingers: int, num_joints: int, lengths=None, excluded=(),
                    unreachable=(), covered=()):
    """Static index pairs (Python ints) checked by :func:`rule_link_collision`.

    Link ``u = f J + j``.  Segment pairs: links of different fingers, and non-adjacent
    links of one finger, except the ``excluded`` pairs ``(u, v)``, ``u < v`` (a hand's
    ``info.excluded_links``: bodies its model never lets collide; a fingertip counts as its
    finger's last link there).  Zero-length links (known statically, e.g. the Salisbury yaw link,
    a point at the proximal joint, or padding joints) are merged into the next link of their
    finger, which starts at the same point, and skipped (the links on either side of one
    count as adjacent).  Tip pairs: fingertip ``f`` vs the
    links of the other fingers, and fingertip pairs.  The ``unreachable`` pairs
    ``(kind, i, k)`` (a hand's ``info.unreachable_pairs``: kind ``"link"``, ``"tip_link"`` or
    ``"tip_tip"``, the pair of that list) are dropped: no in-range genome brings them together.
    A fingertip of the ``covered`` fingers (its sphere inside its finger's last capsule, which
    ends at the fingertip centre: :func:`covered_tips`) adds nothing to its last link's
    checks, so its pairs that a checked or unreachable pair of that link implies are dropped.
    """
    n = num_fingers * num_joints
    keep = [True] * n
    if lengths is not None:
        for u in range(n):
            f, j = divmod(u, num_joints)
            keep[u] = not (lengths[f, j] == 0.0 and j < num_joints - 1)
    # a link's rank among the kept links of its finger: links on either side of a skipped
    # point link meet at that point and count as adjacent
    rank = [sum(keep[u - j:u]) for u in range(n) for j in [u % num_joints]]
    seg = []
    for u in range(n):
        for v in range(u + 1, n):
            fu, fv = u // num_joints, v // num_joints
            if not (keep[u] and keep[v]) or (fu == fv and abs(rank[u] - rank[v]) <= 1):
                continue
            if (u, v) in excluded or ("link", u, v) in unreachable:
                continue
            seg.append((u, v))
    last = lambda f: f * num_joints + num_joints - 1  # noqa: E731
    pair = lambda u, v: (min(u, v), max(u, v))  # noqa: E731
    # link pairs whose verdict is settled: checked, or never within reach
    settled = set(seg) | {(u, v) for kind, u, v in unreachable if kind == "link"}
    tip_seg = [(f, v) for f in range(num_fingers) for v in range(n)
               if keep[v] and v // num_joints != f
               and pair(last(f), v) not in excluded
               and ("tip_link", f, v) not in unreachable
               and not (f in covered and pair(last(f), v) in settled)]
    tip_links = set(tip_seg) | {(f, v) for kind, f, v in unreachable if kind == "tip_link"}
    tip_tip = [(a, b) for a in range(num_fingers) for b in range(a + 1, num_fingers)
               if ("tip_tip", a, b) not in unreachable
               and not (a in covered and b in covered and pair(last(a), last(b)) in settled)
               and not (a in covered and (b, last(a)) in tip_links)
               and not (b in covered and (a, last(b)) in tip_links)]
    return seg, tip_seg, tip_tip


def covered_tips(hand: Hand) -> tuple[int, ...]:
    """Fingers whose fingertip sphere lies inside their last link's capsule (radius at most
    the link's, both known at trace time); the capsule's segment ends at the fingertip
    centre, so any overlap of the sphere is an overlap of the capsule."""
    rt, rl = static_value(hand.fingertip_radius), static_value(hand.link_radius)
    if rt is None or rl is None:
        return ()
    rt = np.broadcast_to(np.asarray(rt), hand.lower.shape[:1])
    rl = np.broadcast_to(np.asarray(rl), hand.lower.shape)
    return tuple(f for f in range(hand.num_fingers) if rt[f] <= rl[f, -1])


def rule_link_collision(ctx: GraspContext) -> jax.Array:
    """Self-collision of the link capsules (any hand): no two links and no fingertips overlap.

    Links are capsules of radius ``link_radius`` around their segments.  Fails when two
    capsules overlap (Ericson segment-segment distance below the sum of their radii;
    adjacent links of one finger are skipped, non-adjacent ones of the same finger are
    checked), when a fingertip sphere overlaps a link of another finger, or two fingertip
    spheres overlap; pairs of bodies the hand's model never lets collide
    (``info.excluded_links``) are skipped, and so are the pairs no in-range genome brings
    together (``info.unreachable_pairs``, computed when a model is loaded) and the pairs of a
    fingertip inside its own distal capsule that the capsule's pairs imply
    (:func:`covered_tips`: every fingertip of the Shadow and Allegro models).  A box link
    (two face sides, ``hand.link_sides``) is checked as its box instead of its axis capsule
    (:func:`_link_collision_faces`).  Zero-length links
    are merged into the next link (see :func:`collision_pairs`); for the Salisbury hand this
    leaves 12 link pairs, 12 tip-link pairs and 3 tip pairs.
    """
    hand = ctx.hand
    starts, ends = _segments(ctx)
    f, j = hand.num_fingers, len(starts)
    seg, tip_seg, tip_tip = collision_pairs(f, j, static_link_lengths(hand),
                                            frozenset(hand.info.excluded_links),
                                            frozenset(hand.info.unreachable_pairs),
                                            covered_tips(hand))
    t = _tips(ctx)
    faces = _face_sides(hand)
    ok = jnp.asarray(True)
    if faces is not None:  # pairs with a box link: checked as its box (its side capsules)
        boxed = lambda u: len(faces[divmod(u, j)]) == 2  # noqa: E731
        ok = _link_collision_faces(ctx, starts, ends, j,
                                   [(u, v) for u, v in seg if boxed(u) or boxed(v)], faces)
        seg = [(u, v) for u, v in seg if not (boxed(u) or boxed(v))]
        if not (seg or tip_seg or tip_tip):
            return ok
    if len(seg) + len(tip_seg) + len(tip_tip) > _UNROLLED_PAIRS:
        return ok & _link_collision_gathered(hand, starts, ends, t, j, seg, tip_seg, tip_tip)
    shared = jnp.ndim(hand.link_radius) == 0 and jnp.ndim(hand.fingertip_radius) == 0
    rl, rt = hand.link_radius, hand.fingertip_radius
    # one elementwise evaluation per checked pair (slices of the [F] components): no
    # gathers, and none of the pairs that a broadcast [F, F] block would add
    for u, v in seg:
        (fu, ju), (fv, jv) = divmod(u, j), divmod(v, j)
        d2 = segment_distance2_c(_at(starts[ju], fu), _at(ends[ju], fu),
                                 _at(starts[jv], fv), _at(ends[jv], fv))
        need = 2.0 * rl if shared else _link_radius(hand, fu, ju) + _link_radius(hand, fv, jv)
        ok = ok & (d2 >= jnp.square(need))
    for fu, v in tip_seg:
        fv, jv = divmod(v, j)
        d2 = point_segment_distance2_c(_at(t, fu), _at(starts[jv], fv), _at(ends[jv], fv))
        need = rt + rl if shared else _tip_radius(hand, fu) + _link_radius(hand, fv, jv)
        ok = ok & (d2 >= jnp.square(need))
    for a, b in tip_tip:
        diff = tuple(x[..., a] - x[..., b] for x in t)
        need = 2.0 * rt if shared else _tip_radius(hand, a) + _tip_radius(hand, b)
        ok = ok & (dot_c(diff, diff) >= jnp.square(need))
    return ok


#: Above this many checked pairs :func:`rule_link_collision` gathers the pairs into arrays
#: (one vectorised distance computation) instead of one elementwise computation per pair: the
#: per-pair form is the faster program for a few dozen pairs, but its compile time grows with
#: their number (hundreds for a five-finger hand).
_UNROLLED_PAIRS = 64


def _link_collision_gathered(hand, starts, ends, tips, j, seg, tip_seg, tip_tip):
    """:func:`rule_link_collision` for many pairs: every pair's operands gathered into
    ``[P]`` arrays by static slices (:func:`_take`, the pairs in :func:`_diagonal_order`),
    one vectorised distance per kind of pair."""
    rl = np.broadcast_to(np.asarray(static_value(hand.link_radius)
                                    if static_value(hand.link_radius) is not None
                                    else hand.link_radius), hand.lower.shape)
    rt = np.broadcast_to(np.asarray(static_value(hand.fingertip_radius)
                                    if static_value(hand.fingertip_radius) is not None
                                    else hand.fingertip_radius), hand.lower.shape[:1])
    # [J * F] per component, index u = jj * F + f (finger-major pairs from collision_pairs
    # use u = f * J + jj)
    f_count = hand.num_fingers
    s_all, e_all = _flat(starts, f_count), _flat(ends, f_count)
    tip = tuple(jnp.broadcast_to(x, _batch(x, f_count)) for x in tips)
    col = lambda u: (u % j) * f_count + u // j

    ok = jnp.asarray(True)
    if seg:
        a, b, need = (np.array(c) for c in zip(*_diagonal_order(
            [(col(u), col(v), rl[u // j, u % j] + rl[v // j, v % j]) for u, v in seg])))
        d2 = segment_distance2_c(_take(s_all, a), _take(e_all, a), _take(s_all, b), _take(e_all, b))
        ok = ok & jnp.all(d2 >= need * need)
    if tip_seg:
        fa, b, need = (np.array(c) for c in zip(*_diagonal_order(
            [(fu, col(v), rt[fu] + rl[v // j, v % j]) for fu, v in tip_seg], symmetric=False)))
        d2 = point_segment_distance2_c(_take(tip, fa), _take(s_all, b), _take(e_all, b))
        ok = ok & jnp.all(d2 >= need * need)
    if tip_tip:
        fa, fb, need = (np.array(c) for c in zip(*_diagonal_order(
            [(a, b, rt[a] + rt[b]) for a, b in tip_tip])))
        diff = tuple(x - y for x, y in zip(_take(tip, fa), _take(tip, fb)))
        ok = ok & jnp.all(dot_c(diff, diff) >= need * need)
    return ok


def _at(v, i):
    """Entry ``i`` of the last axis of each of the components ``v``."""
    return tuple(x[..., i] for x in v)


def _face_sides(hand: Hand):
    """``[F, J]`` object array of the side slots that :func:`rule_link_collision` checks for
    each link (:func:`jaxgrasp.hands.face_sides`), or ``None`` when the hand has no such sides
    known at trace time."""
    if hand.link_sides is None:
        return None
    sides, radii = static_value(hand.link_sides), static_value(hand.link_side_radius)
    rl = static_value(hand.link_radius)
    if sides is None or radii is None or rl is None:
        return None
    used = face_sides(sides, radii, rl)
    if not used.any():
        return None
    out = np.empty(hand.lower.shape, object)
    for f, jj in np.ndindex(out.shape):
        out[f, jj] = tuple(int(k) for k in np.nonzero(used[f, jj])[0])
    return out


def _link_collision_faces(ctx, starts, ends, j, seg, faces):
    """The link pairs ``seg`` of :func:`rule_link_collision` with a box link (two face sides,
    :func:`_face_sides`) checked as that box: its centre segment swept by its cross-section,
    the rectangle of half-axes ``u``, ``v`` (:func:`jaxgrasp.hands.box_section`; where the
    sides are no box's, the rounded slab of the two face capsules: ``u`` joins them, ``v =
    0``, and a ball of their radius).  Two such bodies are apart when their centre segments'
    closest points are farther apart than the sum of their extents along that direction,
    ``r + |u . d| + |v . d|`` each (the plane normal to the closest direction separates the
    segments; sound, and exact for side-by-side links).  A link whose axis capsule reaches
    out of the box (a distal link holding its fingertip: covered_tips) keeps it too; every
    other link is its axis capsule (``u = v = 0``)."""
    hand = ctx.hand
    f_count = hand.num_fingers
    rl = np.broadcast_to(np.asarray(static_value(hand.link_radius)), hand.lower.shape)
    sides, radii = static_value(hand.link_sides), static_value(hand.link_side_radius)
    used = face_sides(sides, radii, rl)
    parts = kin_parts(ctx)
    zero = jnp.zeros(())
    # the pieces: the [J F] axis capsules first, then each box link
    a_parts, b_parts = [_flat(starts, f_count)], [_flat(ends, f_count)]
    axis_zero = tuple(jnp.zeros_like(x) for x in a_parts[0])
    u_parts, v_parts = [axis_zero], [axis_zero]
    pieces, offset = {}, j * f_count
    for jj in range(j):
        boxes = []  # (finger, link-frame a, b, u, v, ball radius, inner half-thickness)
        for f in range(f_count):
            if len(faces[f, jj]) != 2:
                continue
            box = box_section(sides[f, jj], radii[f, jj], used[f, jj])
            if box is not None:
                a, b, u, v = box
                boxes.append((f, a, b, u, v, 0.0, min(np.linalg.norm(u), np.linalg.norm(v))))
            else:  # the face capsules' slab
                k0, k1 = faces[f, jj]
                r = float(min(radii[f, jj, k0], radii[f, jj, k1]))
                a, b = 0.5 * (sides[f, jj, k0] + sides[f, jj, k1])
                boxes.append((f, a, b, 0.5 * (sides[f, jj, k0, 0] - sides[f, jj, k1, 0]),
                              np.zeros(3), r, r))
        if not boxes:
            continue
        pj, rj = parts.joints[jj], parts.rotations[jj]

        def world(i, origin, pj=pj, rj=rj, boxes=boxes):  # boxes' link-frame vectors i
            return tuple(jnp.stack(  # as [..., L] components
                [(pj[r][..., bx[0]] if origin else 0.0)
                 + sum(rj[r][c][..., bx[0]] * float(bx[i][c]) for c in range(3))
                 for bx in boxes], axis=-1) for r in range(3))

        a_parts.append(world(1, True))
        b_parts.append(world(2, True))
        u_parts.append(world(3, False))
        v_parts.append(world(4, False))
        for i, bx in enumerate(boxes):
            pieces[(bx[0], jj)] = (offset + i, bx[5], bx[6])
        offset += len(boxes)
    shape = np.broadcast_shapes(*(np.shape(x)[:-1] for part in a_parts + b_parts
                                  for x in part))
    cat = lambda parts: tuple(jnp.concatenate(  # noqa: E731
        [jnp.broadcast_to(p[c] + zero, shape + np.shape(p[c])[-1:]) for p in parts], axis=-1)
        for c in range(3))
    a_all, b_all, u_all, v_all = cat(a_parts), cat(b_parts), cat(u_parts), cat(v_parts)

    def of(u):
        f, jj = divmod(u, j)
        axis = [(jj * f_count + f, float(rl[f, jj]))]
        box = pieces.get((f, jj))
        return axis if box is None else [box[:2]] + (axis if rl[f, jj] > box[2] else [])

    pairs = [(x, y, rx + ry) for u, v in seg for x, rx in of(u) for y, ry in of(v)]
    if not pairs:
        return jnp.asarray(True)
    # the pairs gathered into [P] arrays by static slices, one vectorised distance for all
    xs, ys, need = (np.array(c) for c in zip(*_diagonal_order(pairs)))
    diff = segment_closest_c(_take(a_all, xs), _take(b_all, xs), _take(a_all, ys), _take(b_all, ys))
    d = jnp.sqrt(dot_c(diff, diff))
    spread = sum(jnp.abs(dot_c(_take(w, i), diff)) for w in (u_all, v_all) for i in (xs, ys))
    return jnp.all(d >= need.astype(np.float32) + spread / jnp.maximum(d, 1e-12))


def _diagonal_order(pairs, symmetric=True):
    """The pairs ``(x, y, ...)`` ordered by ``(y - x, x)`` (``x <= y`` first when
    ``symmetric``), so that runs of consecutive ``x`` meet runs of consecutive ``y`` and
    :func:`_take` gathers each side with few slices."""
    if symmetric:
        pairs = [(min(x, y), max(x, y), *rest) for x, y, *rest in pairs]
    return sorted(pairs, key=lambda p: (p[1] - p[0], p[0]))


def _take(v, idx):
    """``v[..., idx]`` per component for static indices ``idx``: a concatenation of static
    slices (:func:`_runs`), which XLA fuses into the computation that reads it (a gather or
    a 0/1 matrix product is a separate pass over the batch)."""
    return tuple(jnp.concatenate([x[..., a:b] for a, b in _runs(idx)], axis=-1) for x in v)


def _runs(idx) -> list[tuple[int, int]]:
    """Static indices as ``(start, stop)`` runs of consecutive ones: ``[3, 4, 5, 1]`` ->
    ``[(3, 6), (1, 2)]``."""
    runs = []
    for i in map(int, idx):
        if runs and runs[-1][1] == i:
            runs[-1] = (runs[-1][0], i + 1)
        else:
            runs.append((i, i + 1))
    return runs


def _flat(per_joint, f_count):
    """Per component the ``[..., J F]`` concatenation of per-joint ``[..., F]`` components,
    index ``j F + f``."""
    return tuple(jnp.concatenate([jnp.broadcast_to(p[c], _batch(p[c], f_count))
                                  for p in per_joint], axis=-1) for c in range(3))


def _batch(x, f_count):
    return tuple(np.shape(x)[:-1]) + (f_count,)


def rule_fingertip_penetration(ctx: GraspContext) -> jax.Array:
    """Fingertips may sink at most ``max_penetration`` into the object (paper 4.6).

    Penetration = ``fingertip_radius - signed_distance(object, tip)``; fails when it exceeds
    ``params.max_penetration`` for any finger.
    """
    sdf = ctx.obj.query_signed_distance(sphere_query(ctx))
    pen = ctx.hand.fingertip_radius - sdf
    return jnp.all(pen <= ctx.params.max_penetration)


def _palm_clearance(planes, x):
    """Per palm solid ``p`` the clearance ``max_k (n_pk . x - d_pk)`` of points ``x`` (component
    form): positive outside the solid (the distance to the nearest face plane), in.  Constant
    planes are folded: a zero coefficient drops out and ``(0, 0, 1, 0)`` gives ``z`` itself."""
    known = static_value(planes)
    out = []
    for p in range(planes.shape[0]):
        best = None
        for k in range(planes.shape[1]):
            if known is not None:
                row = known[p, k]
                if not row[:3].any():
                    continue  # a padding row never bounds the solid
                val = _static_dot(row[:3], x)
                if row[3] != 0.0:
                    val = val - float(row[3])
            else:
                val = (planes[p, k, 0] * x[0] + planes[p, k, 1] * x[1]
                       + planes[p, k, 2] * x[2] - planes[p, k, 3])
            best = val if best is None else jnp.maximum(best, val)
        if best is not None:
            out.append(best)
    return out


def rule_palm(ctx: GraspContext) -> jax.Array:
    """Nothing goes through the palm (the hand's ``palm_planes`` solids).

    Every link end (joints past the first and fingertip centres) lies at least
    ``params.palm_clearance`` outside every palm solid and every fingertip sphere lies
    outside it (clearance ``>= fingertip_radius``).  The clearance of a point is the largest
    signed distance to the solid's face planes (exact for the Salisbury half-space; for a
    polytope a lower bound of the distance near its edges).  The ends of the links in
    ``info.palm_exempt_links`` (bodies the hand's model never lets touch the palm) are not
    checked.  Satisfied for a hand without a palm.
    """
    planes = ctx.hand.palm_planes
    _, ends = _segments(ctx)
    exempt = ctx.hand.info.palm_exempt_links
    known = static_value(planes)
    if known is not None and known.shape[0] > 1:  # several solids: one batched product
        return _palm_ok_batched(ctx, known, ends, exempt)
    links_ok = jnp.asarray(True)
    for j, e in enumerate(ends):
        skip = None
        if exempt:  # links whose bodies never touch the palm in the hand's model
            skip = np.array([f * len(ends) + j in exempt for f in range(ctx.hand.num_fingers)])
            if skip.all():
                continue
        for c in _palm_clearance(planes, e):
            ok = c >= ctx.params.palm_clearance
            links_ok = links_ok & jnp.all(ok if skip is None else (ok | skip))
    tips_ok = jnp.asarray(True)
    for c in _palm_clearance(planes, _tips(ctx)):
        tips_ok = tips_ok & jnp.all(c >= ctx.hand.fingertip_radius)
    return links_ok & tips_ok


def _side_capsules(ctx: GraspContext, j: int):
    """The side capsules of link ``j`` (``hand.link_sides``) as one flat set ``(a, b,
    radius)``: axis ends ``p_j + R_j v`` (components of ``[F' * S]`` arrays, hand frame) and
    radii ``[F' * S]`` (in), or ``None`` when the link has none.  In a hand known at trace
    time only the ``F'`` fingers with a side on this link are computed (a Shadow hand's one
    box link costs one finger, not five), and an empty slot is a sphere of the link's radius
    at its joint (inside its axis capsule); flat sets concatenate into one distance call.
    """
    sides = ctx.hand.link_sides
    if sides is None:
        return None
    known = static_value(sides)
    radii = static_value(ctx.hand.link_side_radius)
    p = kin_parts(ctx)
    pj, rj = p.joints[j], p.rotations[j]
    fingers = slice(None)  # traced sides: every finger, every slot
    if known is not None and radii is not None:
        ends, r_side = known[:, j], radii[:, j]  # [F, S, 2, 3], [F, S]
        slot = np.any(ends, axis=(2, 3))
        (fingers,) = np.nonzero(slot.any(axis=1))
        if len(fingers) == 0:
            return None
        ends, r_side, slot = ends[fingers], r_side[fingers], slot[fingers]
        r_link = _link_radius(ctx.hand, slice(None), j)
        if isinstance(r_link, (np.ndarray, np.generic, float)):
            r_link = np.broadcast_to(r_link, (len(known),))[fingers]
            r_side = np.where(slot, r_side, r_link[:, None])
    else:
        ends, r_side = sides[:, j], ctx.hand.link_side_radius[:, j]

    def take(x):  # a finger component [F] as [F', 1], against the slots [F', S]
        return x[fingers][:, None] if np.ndim(x) else x

    def point(e):
        return tuple(jnp.ravel(take(pj[r]) + sum(take(rj[r][c]) * ends[..., e, c]
                                                  for c in range(3))) for r in range(3))

    return point(0), point(1), (np.ravel(r_side) if isinstance(r_side, np.ndarray)
                                 else jnp.ravel(r_side))


def _static_greater(x, y) -> bool:
    """True when ``x`` and ``y`` are known at trace time and ``x > y`` everywhere."""
    x, y = static_value(x), static_value(y)
    return x is not None and y is not None and bool(np.all(x > y))


def rule_link_penetration(ctx: GraspContext) -> jax.Array:
    """No link capsule sinks deeper than ``max_link_depth`` into the object.

    For every link segment (axis from joint ``j`` to joint ``j + 1``; the distal one up to
    where the fingertip sphere covers the capsule, ``sqrt(r_tip^2 - r_link^2)`` before the
    fingertip centre) the smallest signed distance of its axis to the object must be at least
    ``need = link_radius - max_link_depth``.  Links are rigid: the default allows 1/32 in
    (0.8 mm); the soft fingertip has its own limit, ``max_penetration``.

    With ``need > 0`` known at trace time (the usual case) the test is the exact squared
    outside distance ``>= need^2`` (:meth:`~jaxgrasp.objects.Box.segment_gap2_c`); otherwise
    (a depth allowance of a whole link radius or more, or traced parameters) the signed
    distance (:meth:`~jaxgrasp.objects.Box.segment_signed_distance_c`).  Zero-length links
    (the Salisbury yaw link, a point at the proximal joint, which starts the next link) are
    skipped.  A link's side capsules (``hand.link_sides``: a box link's wide faces and long
    edges) take the same test with their own radii, untrimmed, so that no face or edge of a
    box link sinks deeper than the allowance either.
    """
    hand = ctx.hand
    starts, ends = _segments(ctx)
    lengths = static_link_lengths(hand)
    ok = jnp.asarray(True)
    last = len(starts) - 1
    sides = []
    for j, (s, e) in enumerate(zip(starts, ends, strict=True)):
        if j < last and lengths is not None and np.all(lengths[:, j] == 0.0):
            continue  # a point link (Salisbury yaw) is the start of the next link
        r_link = _link_radius(hand, slice(None), j)
        trim = None
        if j == last:  # stop where the fingertip sphere covers the capsule
            trim = jnp.sqrt(jnp.maximum(jnp.square(hand.fingertip_radius)
                                        - jnp.square(r_link), 0.0))
        ok = ok & _capsules_clear(ctx, s, e, r_link, trim)
        sides.append(_side_capsules(ctx, j))
    sides = [x for x in sides if x is not None]
    if sides:  # every link's side capsules in one vectorised call
        a, b = (tuple(jnp.concatenate([x[k][i] for x in sides]) for i in range(3))
                for k in (0, 1))
        radius = (np.concatenate([x[2] for x in sides])
                  if all(isinstance(x[2], np.ndarray) for x in sides)
                  else jnp.concatenate([x[2] for x in sides]))
        ok = ok & _capsules_clear(ctx, a, b, radius, None)
    return ok


def _capsules_clear(ctx: GraspContext, a, b, radius, trim) -> jax.Array:
    """True when no capsule ``a -> b`` of ``radius`` sinks deeper than ``max_link_depth``.

    A capsule that may only sink less than its radius (``need > 0``, known at trace time) is
    the exact outside distance; a deeper allowance needs the signed depth.
    """
    need = radius - ctx.params.max_link_depth
    if _static_greater(radius, ctx.params.max_link_depth):
        return jnp.all(ctx.obj.segment_gap2_c(a, b, trim) >= jnp.square(need))
    return jnp.all(ctx.obj.segment_signed_distance_c(a, b, trim) >= need)


def _palm_ok_batched(ctx: GraspContext, planes: np.ndarray, ends, exempt) -> jax.Array:
    """:func:`rule_palm` for a palm of several solids (``planes`` ``[S, K, 4]`` known while
    tracing), on ``[..., P]`` arrays of every checked point.  Each distinct face normal (up to
    its sign) is dotted with the points once: the solids of a palm made of boxes share their
    orientations, so a box's six planes cost three products or none."""
    f_count, j_count = ctx.hand.num_fingers, len(ends)
    runs = _runs([j * f_count + f for j in range(j_count) for f in range(f_count)
                  if f * j_count + j not in exempt])
    pts = tuple(jnp.concatenate([x[..., a:b] for a, b in runs], axis=-1)
                for x in _flat(ends, f_count))
    tips = tuple(jnp.broadcast_to(x, _batch(x, f_count)) for x in _tips(ctx))
    rows = [(p, k) for p in range(planes.shape[0]) for k in range(planes.shape[1])
            if planes[p, k, :3].any()]  # padding rows never bound a solid
    if not rows:
        return jnp.asarray(True)
    basis, which = [], {}
    for p, k in rows:
        n = planes[p, k, :3]
        for i, m in enumerate(basis):
            if np.array_equal(n, m) or np.array_equal(n, -m):
                which[p, k] = (i, 1.0 if np.array_equal(n, m) else -1.0)
                break
        else:
            which[p, k] = (len(basis), 1.0)
            basis.append(n)

    def clearance(x):  # per solid, [..., N] of the points x (components)
        dots = [_static_dot(n, x) for n in basis]
        out = {}
        for p, k in rows:
            i, sign = which[p, k]
            val = (dots[i] if sign > 0 else -dots[i]) - float(planes[p, k, 3])
            out[p] = val if p not in out else jnp.maximum(out[p], val)
        return list(out.values())

    # the smallest clearance over the solids first, then one reduction over the points
    links_ok = jnp.all(functools.reduce(jnp.minimum, clearance(pts)) >= ctx.params.palm_clearance)
    tips_ok = jnp.all(functools.reduce(jnp.minimum, clearance(tips)) >= ctx.hand.fingertip_radius)
    return links_ok & tips_ok


def _static_dot(n: np.ndarray, x):
    """``n . x`` for a normal known while tracing and points ``x`` (components): zero
    coefficients drop out and unit ones multiply by nothing."""
    val = None
    for c, xi in zip(map(float, n), x, strict=True):
        if c != 0.0:
            term = xi if c == 1.0 else (-xi if c == -1.0 else c * xi)
            val = term if val is None else val + term
    return val


RULES: dict[str, Callable[[GraspContext], jax.Array]] = {
    "fingertip_separation": rule_fingertip_separation,
    "finger_order": rule_finger_order,
    "thumb_opposition": rule_thumb_opposition,
    "link_collision": rule_link_collision,
    "fingertip_penetration": rule_fingertip_penetration,
    "link_penetration": rule_link_penetration,
    "palm": rule_palm,
}

DEFAULT_RULES: tuple[str, ...] = tuple(RULES)


def feasibility(ctx: GraspContext, rules: Sequence[str] | None = None,
                extra_rules: Mapping[str, Callable] | None = None):
    """Overall feasibility and the per-rule results.

    Args:
        ctx: the grasp context.
        rules: names from :data:`RULES` to apply (default: all, :data:`DEFAULT_RULES`).
        extra_rules: own rules ``name -> fn(ctx) -> bool`` (True = satisfied).

    Returns:
        ``(feasible, reasons)``: ``feasible`` a bool scalar (all rules satisfied) and
        ``reasons`` a dict ``name -> bool`` (True = the rule is satisfied).
    """
    rules = DEFAULT_RULES if rules is None else tuple(rules)
    unknown = [r for r in rules if r not in RULES]
    if unknown:
        raise ValueError(f"unknown rules {unknown}; valid rules: {sorted(RULES)}")
    fns = {name: RULES[name] for name in rules}
    fns.update(dict(extra_rules or {}))
    reasons = {name: jnp.asarray(fn(ctx), dtype=bool) for name, fn in fns.items()}
    feasible = jnp.asarray(True)
    for v in reasons.values():
        feasible = feasible & v
    return feasible, reasons
