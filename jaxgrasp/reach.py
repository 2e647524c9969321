"""Self-collision pairs that no in-range genome can bring together (NumPy, at load time).

A pair of bodies (two link capsules, a fingertip sphere and a link capsule, two fingertip
spheres) is *unreachable* when, for every genome in ``[lower, upper]`` (couplings applied),
the distance between their axes (segments or points) exceeds the sum of their radii by more
than :data:`MARGIN`.  Such a pair never fails :func:`jaxgrasp.rules.rule_link_collision`, so
dropping it leaves the rule's verdict unchanged on every in-range genome.

The proof is a branch and bound over boxes of the genome entries that move the pair:

* Only the angles below the pair's common ancestor matter: for two fingers every angle of
  both chains down to the body (the palm is the common frame); for two links ``j1 < j2`` of
  one finger only the angles ``j1 < k <= j2`` (the angles up to ``j1`` move both links
  rigidly, which keeps their distance).
* Lipschitz bound: turning joint ``k`` by ``dq`` moves a point of the chain below it by at most
  ``|dq|`` times its distance from the joint's anchor, and that distance is at most the
  summed lengths of the links from joint ``k`` to the body (``lever``).  So over a box of
  half-widths ``w`` the distance differs from its value at the box centre by at most
  ``sum_d w_d * (sum of |scale| * lever over the angles that entry d drives, both bodies)``.
* A box whose centre distance minus that bound exceeds the radii sum is cleared; a box whose
  centre is within the radii sum (plus the margin) proves the pair reachable; any other box
  is halved along the entry with the largest error share.  A pair is unreachable when every
  box is cleared within :data:`BUDGET` distance evaluations (otherwise it is kept).

The result holds for the hand's arrays and limits at load time; a hand whose limits are
widened later needs it recomputed.
"""

from __future__ import annotations

import numpy as np

from jaxgrasp.hands import Hand, box_section, face_sides, fingertip_radii, link_radii

__all__ = ["unreachable_pairs", "chain_points", "MARGIN", "BUDGET"]

#: Clearance (in) a pair must keep beyond its radii sum to be dropped: covers the rule's float32
#: rounding (about 1e-6 in on a hand of a few inches) with room to spare.
MARGIN = 1e-3

#: Most distance evaluations spent on one pair before it is kept unproven.
BUDGET = 10_000

#: Random genomes tried first: most reachable pairs touch in one of them, which ends their
#: search at once.
_PROBES = 1024

#: Boxes split per step of :func:`_separated` (one batched evaluation).
_CHUNK = 2048


def _arrays(hand: Hand) -> dict:
    """The hand's arrays as float64 NumPy (the values of its stored dtype)."""
    g = lambda x: np.asarray(x, np.float64)  # noqa: E731
    return dict(bp=g(hand.base_positions), br=g(hand.base_rotations), ax=g(hand.joint_axes),
                off=g(hand.joint_offsets), tip=g(hand.tip_offset), lo=g(hand.lower),
                hi=g(hand.upper))


def _angles(hand: Hand, f: int, q: np.ndarray) -> np.ndarray:
    """``[N, J]`` joint angles of finger ``f`` for its genome rows ``q [N, J]``, couplings
    applied (as :func:`jaxgrasp.kinematics.apply_couplings`)."""
    out = q.copy()
    for c in hand.info.couplings:
        if c.finger == f:
            out[:, c.joint] = c.offset + c.scale * q[:, c.source]
    return out


def chain_points(a: dict, f: int, theta: np.ndarray) -> np.ndarray:
    """``[N, J + 1, 3]`` joint positions and fingertip centre of finger ``f`` for angles
    ``theta [N, J]`` (rad), hand frame, in: the chain of :mod:`jaxgrasp.kinematics` in
    float64 (``a`` from :func:`_arrays`)."""
    n = theta.shape[0]
    r = np.broadcast_to(a["br"][f], (n, 3, 3))
    p = np.broadcast_to(a["bp"][f], (n, 3))
    pts = []
    for j in range(theta.shape[1]):
        p = p + (r.reshape(-1, 3) @ a["off"][f, j]).reshape(n, 3)
        if np.any(theta[:, j]):
            # R rot(axis, q) = R + sin q (R K) + (1 - cos q) (R K^2), the products with the
            # constant K as one [3 N, 3] x [3, 3] matrix product (batched 3 x 3 ones are slow)
            x, y, z = a["ax"][f, j]
            k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
            rk = (r.reshape(-1, 3) @ k).reshape(n, 3, 3)
            rk2 = (rk.reshape(-1, 3) @ k).reshape(n, 3, 3)
            s, c = np.sin(theta[:, j])[:, None, None], np.cos(theta[:, j])[:, None, None]
            r = r + s * rk + (1.0 - c) * rk2
        pts.append(p)
    pts.append(p + (r.reshape(-1, 3) @ a["tip"][f]).reshape(n, 3))
    return np.stack(pts, axis=1)


def _point_segment_d(x, p, q):
    """``[N]`` distance from points ``x`` to segments ``p -> q`` (``[N, 3]``), exact."""
    d = q - p
    dd = np.einsum("ni,ni->n", d, d)
    t = np.clip(np.einsum("ni,ni->n", x - p, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return np.linalg.norm(x - (p + t[:, None] * d), axis=1)


def _segment_d(p1, q1, p2, q2):
    """``[N]`` distance between segments ``p1 -> q1`` and ``p2 -> q2`` (``[N, 3]``).

    The smallest of the four endpoint-to-segment distances and of the distance between the
    closest points of the two lines when they fall inside both segments: the minimum is at
    one of these, and each is the distance of two points of the segments.  Lines within
    1e-6 rad of parallel (``sin^2 <= 1e-12``) skip the interior candidate; that overestimates
    by at most about 2e-6 times the longer segment, far inside :data:`MARGIN`.
    """
    best = np.minimum.reduce([_point_segment_d(p1, p2, q2), _point_segment_d(q1, p2, q2),
                              _point_segment_d(p2, p1, q1), _point_segment_d(q2, p1, q1)])
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, b = (np.einsum("ni,ni->n", u, v) for u, v in ((d1, d1), (d2, d2), (d1, d2)))
    c, f = np.einsum("ni,ni->n", d1, r), np.einsum("ni,ni->n", d2, r)
    den = a * e - b * b
    ok = den > 1e-12 * a * e
    den = np.where(ok, den, 1.0)
    s, t = (b * f - c * e) / den, (a * f - b * c) / den
    ok &= (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    gap = np.linalg.norm(r + s[:, None] * d1 - t[:, None] * d2, axis=1)
    return np.where(ok, np.minimum(best, gap), best)


def _drives(hand: Hand, f: int, moving) -> np.ndarray:
    """``[J, J]`` ``|d angle_k / d genome_d|`` of finger ``f``, for the angles ``k`` in
    ``moving`` (others 0): 1 on the diagonal of an uncoupled joint, ``|scale|`` from a coupled
    joint to its source."""
    j_count = hand.lower.shape[1]
    m = np.zeros((j_count, j_count))
    coupled = {c.joint: c for c in hand.info.couplings if c.finger == f}
    for k in moving:
        if k in coupled:
            m[k, coupled[k].source] = abs(coupled[k].scale)
        else:
            m[k, k] = 1.0
    return m


def _side_weight(hand, f, end, moving, lengths):
    """``[J]`` error per radian of each genome entry of finger ``f`` on a body whose farthest
    point is joint ``end + 1`` (link ``end``'s end; the fingertip: ``end = J - 1``): the
    entries' drive of the ``moving`` angles times each angle's lever (the summed lengths of the
    links ``k .. end``)."""
    lever = np.array([lengths[f, k:end + 1].sum() for k in range(hand.lower.shape[1])])
    return lever @ _drives(hand, f, moving)


def _separated(dist, lo, hi, weight, need) -> bool:
    """True when ``dist(x) > need`` is proven for every ``x`` in the box ``lo .. hi`` (``[D]``)
    by halving boxes (the module docstring); ``dist`` maps ``[N, D]`` to ``[N]``, and differs
    from its value at a box's centre by at most ``half-widths @ weight``.  The open boxes of
    smallest lower bound are split first: a reachable pair then meets its collision soon."""
    if not lo.size:  # nothing moves the pair
        return bool(dist(lo[None])[0] > need)
    rng = np.random.default_rng(0)
    if np.any(dist(lo + (hi - lo) * rng.random((_PROBES, lo.size))) <= need):
        return False
    lo, hi = lo[None], hi[None]
    bound = dist(0.5 * (lo + hi)) - 0.5 * (hi - lo) @ weight
    spent = 1
    while True:
        keep = bound <= need
        lo, hi, bound = lo[keep], hi[keep], bound[keep]
        if not len(lo):
            return True
        pick = np.argsort(bound)[:_CHUNK]
        if spent + 2 * len(pick) > BUDGET:
            return False
        rest = np.ones(len(lo), bool)
        rest[pick] = False
        plo, phi = lo[pick], hi[pick]
        w = 0.5 * (phi - plo)
        k = np.argmax(w * weight, axis=1)
        rows = np.arange(len(pick))
        cut = 0.5 * (plo[rows, k] + phi[rows, k])
        hi_a, lo_b = phi.copy(), plo.copy()
        hi_a[rows, k] = cut
        lo_b[rows, k] = cut
        clo, chi = np.concatenate([plo, lo_b]), np.concatenate([hi_a, phi])
        d = dist(0.5 * (clo + chi))
        spent += len(clo)
        if np.any(d <= need):
            return False
        lo, hi = np.concatenate([lo[rest], clo]), np.concatenate([hi[rest], chi])
        bound = np.concatenate([bound[rest], d - 0.5 * (chi - clo) @ weight])


def _pair_unreachable(hand, a, lengths, body_a, body_b, need) -> bool:
    """Whether bodies ``(finger, link, is_tip)`` ``body_a`` and ``body_b`` stay more than
    ``need`` apart over the genome box."""
    (fa, ja, tip_a), (fb, jb, tip_b) = body_a, body_b
    j_count = hand.lower.shape[1]
    if fa == fb:  # one finger: the angles between the two links (ja < jb)
        moving_a, moving_b = (), range(ja + 1, jb + 1)
    else:
        moving_a, moving_b = range(ja + 1), range(jb + 1)
    fingers = [fa] if fa == fb else [fa, fb]
    # genome entries: [finger, joint] of the searched (lo < hi) joints that move the pair
    wa = _side_weight(hand, fa, ja, moving_a, lengths)
    wb = _side_weight(hand, fb, jb, moving_b, lengths)
    weights = {fa: wa} if fa == fb else {fa: wa, fb: np.zeros(j_count)}
    weights[fb] = weights[fb] + wb
    dims = [(f, j) for f in fingers for j in range(j_count)
            if a["hi"][f, j] > a["lo"][f, j] and weights[f][j] > 0]
    lo = np.array([a["lo"][f, j] for f, j in dims])
    hi = np.array([a["hi"][f, j] for f, j in dims])
    weight = np.array([weights[f][j] for f, j in dims])
    mid = 0.5 * (a["lo"] + a["hi"])

    def points(f, x, jb_, tip):
        q = np.repeat(mid[f][None], len(x), axis=0)
        for i, (g, j) in enumerate(dims):
            if g == f:
                q[:, j] = x[:, i]
        pts = chain_points(a, f, _angles(hand, f, q))
        return pts[:, -1] if tip else (pts[:, jb_], pts[:, jb_ + 1])

    def dist(x):
        pa, pb = points(fa, x, ja, tip_a), points(fb, x, jb, tip_b)
        if tip_a and tip_b:
            return np.linalg.norm(pa - pb, axis=1)
        if tip_a:
            return _point_segment_d(pa, *pb)
        return _segment_d(*pa, *pb)

    return _separated(dist, lo, hi, weight, need)


def _reach_radii(hand: Hand, a) -> np.ndarray:
    """``[F, J]`` how far each link's collision capsules reach from its axis segment (in): its
    capsule radius, or where the self-collision rule checks a link's face sides
    (:func:`jaxgrasp.hands.face_sides`), the farthest of their surfaces and of the box's
    corners (:func:`jaxgrasp.hands.box_section`)."""
    lr = np.array(link_radii(hand), np.float64)
    if hand.link_sides is None:
        return lr
    sides = np.asarray(hand.link_sides, np.float64)
    radii = np.asarray(hand.link_side_radius, np.float64)
    used = face_sides(sides, radii, lr)
    ends = np.concatenate([a["off"][:, 1:], a["tip"][:, None]], axis=1)     # [F, J, 3]

    def reach(p, d):  # how far point p is from the link's segment 0 -> d
        t = np.clip(p @ d / max(d @ d, 1e-24), 0.0, 1.0)
        return np.linalg.norm(p - t * d)

    for f, j, k in zip(*np.nonzero(used), strict=True):
        for p in sides[f, j, k]:  # the side's ends
            lr[f, j] = max(lr[f, j], reach(p, ends[f, j]) + radii[f, j, k])
    for f, j in zip(*np.nonzero(used.sum(-1) == 2), strict=True):
        box = box_section(sides[f, j], radii[f, j], used[f, j])
        if box is not None:  # the box's corners
            c, e, u, v = box
            lr[f, j] = max([lr[f, j]] + [reach(p + s1 * u + s2 * v, ends[f, j]) for p in (c, e)
                                         for s1 in (1, -1) for s2 in (1, -1)])
    return lr


def unreachable_pairs(hand: Hand, seg, tip_seg, tip_tip) -> tuple[tuple[str, int, int], ...]:
    """The pairs of :func:`jaxgrasp.rules.collision_pairs`' lists that no genome in
    ``[lower, upper]`` brings within their radii sum plus :data:`MARGIN` (module docstring).

    Args:
        hand: a concrete hand (NumPy-convertible arrays).
        seg: link pairs ``(u, v)``, ``u = f J + j``; tip_seg: ``(fingertip f, link v)``;
            tip_tip: fingertip pairs ``(a, b)``.

    Returns:
        Sorted ``(kind, i, k)`` with kind ``"link"`` (a pair of ``seg``), ``"tip_link"`` (of
        ``tip_seg``) or ``"tip_tip"`` (of ``tip_tip``).
    """
    a = _arrays(hand)
    j_count = hand.lower.shape[1]
    lengths = np.linalg.norm(np.concatenate([a["off"][:, 1:], a["tip"][:, None]], axis=1),
                             axis=-1)
    lr, rt = _reach_radii(hand, a), np.asarray(fingertip_radii(hand), np.float64)
    out = []
    for u, v in seg:
        (fu, ju), (fv, jv) = divmod(u, j_count), divmod(v, j_count)
        need = lr[fu, ju] + lr[fv, jv] + MARGIN
        if _pair_unreachable(hand, a, lengths, (fu, ju, False), (fv, jv, False), need):
            out.append(("link", u, v))
    for f, v in tip_seg:
        fv, jv = divmod(v, j_count)
        need = rt[f] + lr[fv, jv] + MARGIN
        if _pair_unreachable(hand, a, lengths, (f, j_count - 1, True), (fv, jv, False), need):
            out.append(("tip_link", f, v))
    for fa, fb in tip_tip:
        need = rt[fa] + rt[fb] + MARGIN
        if _pair_unreachable(hand, a, lengths, (fa, j_count - 1, True), (fb, j_count - 1, True),
                             need):
            out.append(("tip_tip", fa, fb))
    return tuple(sorted(out))
