"""Baseline (a): the paper's fitness and jaxgrasp's GA written in plain, vectorised NumPy.

This is the implementation a competent NumPy user would write: every function works on whole
arrays with a leading population axis ``[P, ...]``; there is a Python loop over generations
(and over the 3 joints of a finger in the forward kinematics), nothing else. It is not
deliberately slow and not heroically optimised (no numexpr, no in-place buffer juggling, no
Numba).

The math is a transcription of ``jaxgrasp/kinematics.py`` and ``jaxgrasp/fitness.py`` with the
default :class:`~jaxgrasp.fitness.FitnessParams` (its numeric values -- sphere radius, max
penetration, link depth, planes per sphere, contact depth, palm clearance -- are read from the
problem's params; finger roles (0, 1, 2) and the contact gate of the triangle terms) and the
default weights (sphere_area + triangle_area - angle_spread + contact_planes + raccoon_angle)
and ALL default feasibility rules (fingertip_separation, finger_order, thumb_opposition,
link_collision, fingertip_penetration, link_penetration, palm).
Only the hand's arrays are taken from ``jaxgrasp.hands.salisbury_hand()`` (via ``np.asarray``).

Precision: ``dtype`` is a parameter; float32 by default (the precision jaxgrasp computes in),
float64 is available for reference checks.

The GA (:func:`run_ga`) uses the operators of ``jaxgrasp/evolve.py`` (see its module docstring):
tournament selection (size 3), subtree crossover of one finger (rate 0.9) keeping the better
sibling, per-gene Gaussian mutation (rate 1/9, scale annealed 0.1 -> 0.01 of each joint's range
over the nominal run length, as ``GraspProblem.search`` sets it up), reflection at the bounds,
2 elites, infeasible genomes replaced by copies of feasible ones, an initial population redrawn
up to 10 times where infeasible. Random numbers come from ``numpy.random.Generator`` (PCG64).
It can run ``B`` independent searches at once (arrays ``[B, N, D]``), the NumPy counterpart of
``jaxgrasp.evolve.run_batch``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

# faces +x, -x, +y, -y, +z, -z: normal axis and sign
FACE_AXES = np.array([0, 0, 1, 1, 2, 2])
FACE_SIGNS = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
WORST_ANGLE_SPREAD = math.pi * math.sqrt(2.0) / 3.0


@dataclass(frozen=True)
class NumpyGrasp:
    """Hand + box + fitness parameters as NumPy arrays (the problem of the paper's Example 1)."""

    base_positions: np.ndarray  # [F, 3]
    base_rotations: np.ndarray  # [F, 3, 3]
    joint_axes: np.ndarray      # [F, J, 3]
    joint_offsets: np.ndarray   # [F, J, 3]
    tip_offset: np.ndarray      # [F, 3]
    lower: np.ndarray           # [F, J]
    upper: np.ndarray           # [F, J]
    link_radius: float
    fingertip_radius: float
    box_half: np.ndarray        # [3]
    box_position: np.ndarray    # [3]
    box_rotation: np.ndarray    # [3, 3]
    sphere_radius: float = 0.375
    max_penetration: float = 0.05
    max_link_depth: float = 1.0 / 32.0
    max_planes_per_sphere: float = 3.0
    palm_clearance: float = 0.0
    contact_depth: float = 1.0 / 64.0   # faces count as touched within R - contact_depth
    min_tip_separation: float | None = None  # None: 2 * fingertip_radius
    dtype: type = np.float32

    @property
    def genome_shape(self):
        return self.lower.shape


def make_problem(problem=None, box=None, dtype=np.float32) -> NumpyGrasp:
    """The NumPy problem of a jaxgrasp ``GraspProblem`` and ``Box``.

    Defaults: ``GraspProblem()`` (Salisbury hand, default ``FitnessParams``) and the long box
    1 x 1 x 6 in at (0, 0, 3.75). Only the paper's default weights, all default rules and
    finger roles (0, 1, 2) are implemented; anything else raises ``ValueError``. The numeric
    parameters (sphere radius, penetration limits, contact depth, ...) are read from
    ``problem.params`` so that this baseline follows the library's current defaults.
    """
    if problem is None:
        from jaxgrasp.problem import GraspProblem

        problem = GraspProblem()
    from jaxgrasp.fitness import DEFAULT_RULES, DEFAULT_WEIGHTS

    prm, hand = problem.params, problem.hand
    if dict(problem.weights) != DEFAULT_WEIGHTS or tuple(problem.rules) != DEFAULT_RULES \
            or problem.extra_terms or problem.extra_rules \
            or tuple(prm.finger_roles or hand.roles.triangle or ()) != (0, 1, 2) \
            or not bool(prm.contact_gate):
        raise ValueError("the NumPy baseline implements only the paper's default fitness")
    if np.ndim(prm.sphere_radius) != 0:
        raise ValueError("the NumPy baseline needs one scalar sphere radius")
    if box is None:
        size, position, rotation = (1.0, 1.0, 6.0), (0.0, 0.0, 3.75), np.eye(3)
    else:
        size, position, rotation = box.size, box.position, box.rotation
    a = lambda x: np.asarray(x, dtype=dtype)
    sep = getattr(prm, "min_tip_separation", None)
    return NumpyGrasp(
        base_positions=a(hand.base_positions), base_rotations=a(hand.base_rotations),
        joint_axes=a(hand.joint_axes), joint_offsets=a(hand.joint_offsets),
        tip_offset=a(hand.tip_offset), lower=a(hand.lower), upper=a(hand.upper),
        link_radius=float(hand.link_radius), fingertip_radius=float(hand.fingertip_radius),
        box_half=a(size) / 2, box_position=a(position), box_rotation=a(rotation),
        sphere_radius=float(prm.sphere_radius), max_penetration=float(prm.max_penetration),
        max_link_depth=float(prm.max_link_depth),
        max_planes_per_sphere=float(prm.max_planes_per_sphere),
        palm_clearance=float(prm.palm_clearance),
        contact_depth=float(getattr(prm, "contact_depth", 0.0)),
        min_tip_separation=None if sep is None else float(sep),
        dtype=dtype)


# ----------------------------------------------------------------------------- kinematics


def rodrigues(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """``I + sin(q) K + (1 - cos(q)) K^2`` -> ``[..., 3, 3]`` (axis ``[..., 3]`` broadcast)."""
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                  np.stack([-y, x, zero], -1)], axis=-2)
    k2 = k @ k
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return np.eye(3, dtype=k.dtype) + s * k + (1.0 - c) * k2


def forward_kinematics(pb: NumpyGrasp, q: np.ndarray):
    """``q [P, F, J]`` -> ``(joints [P, F, J, 3], tips [P, F, 3], distal_dirs [P, F, 3])``."""
    n, f, j_count = q.shape
    rot = rodrigues(pb.joint_axes, q)  # [P, F, J, 3, 3]
    r = np.broadcast_to(pb.base_rotations, (n, f, 3, 3))
    p = np.broadcast_to(pb.base_positions, (n, f, 3))
    joints = []
    for j in range(j_count):
        p = p + np.einsum("nfik,fk->nfi", r, pb.joint_offsets[:, j])
        r = r @ rot[:, :, j]
        joints.append(p)
    tip = p + np.einsum("nfik,fk->nfi", r, pb.tip_offset)
    d = tip - p
    n2 = np.sum(d * d, axis=-1, keepdims=True)
    ok = n2 > 1e-30
    dirs = np.where(ok, d / np.sqrt(np.where(ok, n2, 1.0)), 0.0)
    return np.stack(joints, axis=2), tip, dirs


# ----------------------------------------------------------------------------- geometry


def per_face(v: np.ndarray, shift: int) -> np.ndarray:
    """``[..., 6]``: for face ``k`` (normal axis ``a``) component ``(a + shift) % 3`` of ``v``."""
    return v[..., (FACE_AXES + shift) % 3]


def quadrant_area(x, y, r, r2):
    """Signed area of ``disc(0, r) ∩ [0, x] × [0, y]`` (see jaxgrasp.fitness._quadrant_area)."""
    ax = np.minimum(np.abs(x), r)
    ay = np.minimum(np.abs(y), r)
    sx = np.sqrt(np.maximum((r - ax) * (r + ax), 0.0))
    ustar = np.sqrt(np.maximum((r - ay) * (r + ay), 0.0))
    m = np.minimum(ax, ustar)
    big_m = np.maximum(sx, ay)
    angle = np.arctan2(ax * big_m - sx * m, sx * big_m + ax * m)
    g = m * ay + 0.5 * (ax * sx - m * big_m) + 0.5 * r2 * angle
    return np.sign(x) * np.sign(y) * g


def disc_rectangle_area(r2, x0, x1, y0, y1):
    """Area of the disc of squared radius ``r2`` at the origin ∩ ``[x0, x1] × [y0, y1]``."""
    r2 = np.maximum(r2, 0.0)
    r = np.sqrt(r2)
    area = (quadrant_area(x1, y1, r, r2) - quadrant_area(x0, y1, r, r2)
            - quadrant_area(x1, y0, r, r2) + quadrant_area(x0, y0, r, r2))
    gx = np.maximum(np.maximum(x0, -x1), 0.0)
    gy = np.maximum(np.maximum(y0, -y1), 0.0)
    return np.where(gx * gx + gy * gy < r2, np.maximum(area, 0.0), 0.0)


def segment_distance2(p1, q1, p2, q2, eps=1e-12):
    """Squared distance between segments (Ericson 5.1.9, clamped, branch-free) -> ``[...]``."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    a_ok, e_ok = a > eps, e > eps
    a_s = np.where(a_ok, a, 1.0)
    e_s = np.where(e_ok, e, 1.0)
    denom = a * e - b * b
    den_ok = denom > 0.0
    s = np.where(den_ok, np.clip((b * f - c * e) / np.where(den_ok, denom, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / e_s
    s = np.where(t < 0.0, np.clip(-c / a_s, 0.0, 1.0),
                 np.where(t > 1.0, np.clip((b - c) / a_s, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    s_only = np.clip(-c / a_s, 0.0, 1.0)
    t_only = np.clip(f / e_s, 0.0, 1.0)
    s = np.where(a_ok, np.where(e_ok, s, s_only), 0.0)
    t = np.where(a_ok, np.where(e_ok, t, 0.0), np.where(e_ok, t_only, 0.0))
    diff = (p1 + d1 * s[..., None]) - (p2 + d2 * t[..., None])
    return np.sum(diff * diff, -1)


def point_segment_distance2(x, a, b, eps=1e-12):
    d = b - a
    dd = np.sum(d * d, -1)
    ok = dd > eps
    t = np.where(ok, np.clip(np.sum((x - a) * d, -1) / np.where(ok, dd, 1.0), 0.0, 1.0), 0.0)
    diff = x - (a + d * t[..., None])
    return np.sum(diff * diff, -1)


def segment_box_gap2(a, b, h):
    """Exact squared distance from segments ``a -> b`` (box frame, ``[..., 3]``) to the box.

    As in jaxgrasp: the squared distance is convex along the segment and its half-slope
    ``sum_i e_i d_i`` is linear between the slab-plane crossings, so the minimiser is one
    interpolation between the last candidate (end points, crossings) with slope <= 0 and
    the first with slope > 0.
    """
    d = b - a
    excess = lambda t: (a + t[..., None] * d) - np.clip(a + t[..., None] * d, -h, h)
    moving = np.abs(d) > 1e-12
    inv = 1.0 / np.where(moving, d, 1.0)
    ends = np.zeros(a.shape[:-1] + (2,), a.dtype)
    ends[..., 1] = 1.0
    cand = np.concatenate([ends, np.where(moving, np.clip((h - a) * inv, 0.0, 1.0), 0.0),
                           np.where(moving, np.clip((-h - a) * inv, 0.0, 1.0), 0.0)], -1)
    g = np.sum(excess(np.moveaxis(cand, -1, 0)) * d, -1)            # [8, ...]
    g = np.moveaxis(g, 0, -1)                                       # [..., 8]
    i_lo = np.argmax(np.where(g <= 0.0, cand, -1.0), -1)[..., None]  # 0 if none (t = 0)
    i_hi = np.argmin(np.where(g > 0.0, cand, 2.0), -1)[..., None]    # 1 if none (t = 1)
    i_lo = np.where(np.take_along_axis(g, i_lo, -1) <= 0.0, i_lo, 0)
    i_hi = np.where(np.take_along_axis(g, i_hi, -1) > 0.0, i_hi, 1)
    t_lo, g_lo = (np.take_along_axis(x, i_lo, -1)[..., 0] for x in (cand, g))
    t_hi, g_hi = (np.take_along_axis(x, i_hi, -1)[..., 0] for x in (cand, g))
    t_hi = np.maximum(t_hi, t_lo)
    rise = g_hi - g_lo
    step = np.where(rise > 0.0, -g_lo / np.where(rise > 0.0, rise, 1.0), 0.0)
    t = np.clip(t_lo + np.clip(step, 0.0, 1.0) * (t_hi - t_lo), 0.0, 1.0)
    e = excess(t)
    return np.sum(e * e, -1)


def collision_pairs(pb: NumpyGrasp):
    """Index pairs of the capsule collision test (zero-length links merged into the next)."""
    f_count, j_count = pb.lower.shape
    lengths = np.linalg.norm(np.concatenate([pb.joint_offsets[:, 1:], pb.tip_offset[:, None]],
                                            axis=1), axis=-1)
    n = f_count * j_count
    keep = [not (lengths[u // j_count, u % j_count] == 0.0 and u % j_count < j_count - 1)
            for u in range(n)]
    seg = [(u, v) for u in range(n) for v in range(u + 1, n)
           if keep[u] and keep[v]
           and not (u // j_count == v // j_count and abs(u % j_count - v % j_count) <= 1)]
    tip_seg = [(f, v) for f in range(f_count) for v in range(n) if keep[v] and v // j_count != f]
    tip_tip = [(a, b) for a in range(f_count) for b in range(a + 1, f_count)]
    as_idx = lambda pairs: tuple(np.array(x, dtype=np.intp) for x in zip(*pairs, strict=True))
    return as_idx(seg), as_idx(tip_seg), as_idx(tip_tip)


# ----------------------------------------------------------------------------- fitness


def fitness(pb: NumpyGrasp, q: np.ndarray, components: bool = False):
    """``(value [P], feasible [P] bool)`` of genomes ``q [P, F, J]`` (or ``[P, F*J]``), rad.

    With ``components=True`` also returns a dict of the raw terms and the per-rule results.
    """
    dt = pb.dtype
    f_count, j_count = pb.lower.shape
    q = np.asarray(q, dtype=dt).reshape(-1, f_count, j_count)
    joints, tips, dirs = forward_kinematics(pb, q)
    ends = np.concatenate([joints[:, :, 1:], tips[:, :, None]], axis=2)  # [P, F, J, 3]

    # fingertip geometry in the box frame
    h = pb.box_half
    p = (tips - pb.box_position) @ pb.box_rotation             # [P, F, 3]
    ldirs = dirs @ pb.box_rotation
    radius = dt(pb.sphere_radius)
    d = np.abs(p) - h
    out2 = np.square(np.maximum(d, 0.0))
    out2_sum = np.sum(out2, -1, keepdims=True)
    gap = per_face(p, 0) * FACE_SIGNS.astype(dt) - per_face(h, 0)  # [P, F, 6]
    # squared distance to each face rectangle; where the centre is outside the face plane it
    # is the squared distance to the box itself (the same value, written so that faces that
    # tie mathematically -- a centre in an edge or corner region -- tie exactly in floats)
    rect_dist2 = np.where(gap > 0, out2_sum,
                          np.square(gap) + np.maximum(out2_sum - per_face(out2, 0), 0.0))
    sdf = np.sqrt(out2_sum[..., 0]) + np.minimum(np.max(d, -1), 0.0)
    ad = np.abs(gap)
    rho2 = (radius - ad) * (radius + ad)
    hb, hc = per_face(h, 1), per_face(h, 2)
    pbb, pcc = per_face(p, 1), per_face(p, 2)
    areas = disc_rectangle_area(rho2, -hb - pbb, hb - pbb, -hc - pcc, hc - pcc)

    # terms
    sphere = np.sum(areas, axis=(1, 2))
    r2 = np.square(np.maximum(radius - dt(pb.contact_depth), 0.0))  # contact reach^2
    d2min = np.min(rect_dist2, -1)                               # [P, F]
    gate = np.all(d2min < r2, -1)                                # every sphere touches
    a, b, c = tips[:, 0], tips[:, 1], tips[:, 2]                 # finger 1, finger 2, thumb
    ab, ac, bc = b - a, c - a, c - b
    cr = np.cross(ab, ac)
    two_s = np.sqrt(np.sum(cr * cr, -1))
    tri = np.where(gate, 0.5 * two_s, 0.0)
    alpha = np.arctan2(two_s, np.sum(ab * ac, -1))
    beta = np.arctan2(two_s, -np.sum(ab * bc, -1))
    gamma = math.pi - alpha - beta
    third = math.pi / 3.0
    var = (np.square(alpha - third) + np.square(beta - third) + np.square(gamma - third)) / 3.0
    spread = np.where(gate, np.sqrt(np.maximum(var, 0.0)), dt(WORST_ANGLE_SPREAD))
    touched = rect_dist2 < r2
    planes = np.sum(np.minimum(np.sum(touched, -1), pb.max_planes_per_sphere), -1).astype(dt)
    nearest = rect_dist2 <= d2min[..., None]
    u2 = np.square(ldirs)
    normal2 = per_face(u2, 0)
    tangent2 = per_face(u2, 1) + per_face(u2, 2)
    k = np.argmax(np.where(nearest, normal2, -1.0), -1)[..., None]
    un = np.sqrt(np.take_along_axis(normal2, k, -1)[..., 0])
    ut = np.sqrt(np.take_along_axis(tangent2, k, -1)[..., 0])
    raccoon = np.sum(np.where(d2min < r2, np.arctan2(un, ut), 0.0), -1)
    value = (sphere + tri - spread + planes + raccoon).astype(dt)

    # feasibility rules
    rt, rl = pb.fingertip_radius, pb.link_radius
    i, j = np.triu_indices(f_count, 1)
    tdiff = tips[:, i] - tips[:, j]
    sep = 2.0 * rt if pb.min_tip_separation is None else pb.min_tip_separation
    sep_ok = np.all(np.sum(tdiff * tdiff, -1) >= dt(sep) ** 2, -1)
    bp = pb.base_positions
    side = bp[0] - bp[1]
    side = side / np.linalg.norm(side)
    order_ok = np.sum((b - a) * side, -1) <= 0.0
    fwd = bp[2] - 0.5 * (bp[0] + bp[1])
    fwd = fwd / np.linalg.norm(fwd)
    thumb_ok = (np.sum((a - c) * fwd, -1) <= 0.0) & (np.sum((b - c) * fwd, -1) <= 0.0)
    (su, sv), (tu, tv), (pu, pv) = collision_pairs(pb)
    s_flat = joints.reshape(-1, f_count * j_count, 3)
    e_flat = ends.reshape(-1, f_count * j_count, 3)
    d2 = segment_distance2(s_flat[:, su], e_flat[:, su], s_flat[:, sv], e_flat[:, sv])
    coll_ok = np.all(d2 >= dt(2.0 * rl) ** 2, -1)
    d2 = point_segment_distance2(tips[:, tu], s_flat[:, tv], e_flat[:, tv])
    coll_ok &= np.all(d2 >= dt(rt + rl) ** 2, -1)
    tt = tips[:, pu] - tips[:, pv]
    coll_ok &= np.all(np.sum(tt * tt, -1) >= dt(2.0 * rt) ** 2, -1)
    pen_ok = np.all(rt - sdf <= dt(pb.max_penetration), -1)
    la = (joints - pb.box_position) @ pb.box_rotation
    lb = (ends - pb.box_position) @ pb.box_rotation
    # every capsule stays within max_link_depth of the surface; the distal capsule ends where
    # the fingertip sphere covers it, sqrt(rt^2 - rl^2) before the fingertip centre
    cover = dt(math.sqrt(max(rt * rt - rl * rl, 0.0)))
    last = lb[:, :, -1] - la[:, :, -1]
    length = np.sqrt(np.sum(last * last, -1))
    keep = np.maximum(1.0 - cover / np.maximum(length, 1e-9), 0.0)
    lb = lb.copy()
    lb[:, :, -1] = la[:, :, -1] + keep[..., None] * last
    # exact outside distance: the rule allows less than a link radius (rl > max_link_depth)
    gap2 = segment_box_gap2(la, lb, h)
    link_ok = np.all(gap2 >= dt(rl - pb.max_link_depth) ** 2, axis=(1, 2))
    palm_ok = (np.all(ends[..., 2] >= pb.palm_clearance, axis=(1, 2))
               & np.all(tips[..., 2] >= rt, -1))
    rules = {"fingertip_separation": sep_ok, "finger_order": order_ok,
             "thumb_opposition": thumb_ok, "link_collision": coll_ok,
             "fingertip_penetration": pen_ok, "link_penetration": link_ok, "palm": palm_ok}
    feasible = sep_ok & order_ok & thumb_ok & coll_ok & pen_ok & link_ok & palm_ok
    if components:
        comps = {"sphere_area": sphere, "triangle_area": tri, "angle_spread": spread,
                 "contact_planes": planes, "raccoon_angle": raccoon}
        return value, feasible, comps, rules
    return value, feasible


# ----------------------------------------------------------------------------- the GA


@dataclass(frozen=True)
class GAConfig:
    """The GA settings of ``jaxgrasp.config.build(resolve())`` (the paper's Example-1 run)."""

    population_size: int = 400
    num_elites: int = 2
    tournament_size: int = 3
    crossover_rate: float = 0.9
    crossover_groups: int = 1
    mutation_rate: float = 1.0 / 9.0
    mutation_scale: float = 0.1        # fraction of each gene's range at generation 0 ...
    mutation_scale_final: float = 0.01  # ... decayed exponentially to this at schedule_steps
    schedule_steps: int = 5000          # the nominal run length of the schedule
    init_rounds: int = 10


def mutation_scale(cfg: GAConfig, generation: int) -> float:
    """``optax.exponential_decay(s0, steps, s1 / s0)`` at ``generation`` (no staircase)."""
    rate = cfg.mutation_scale_final / cfg.mutation_scale
    return cfg.mutation_scale * rate ** (generation / max(cfg.schedule_steps, 1))


def reflect(x, lo, hi):
    """Fold ``x`` back into ``[lo, hi]`` by mirror reflection (zero-width genes pinned)."""
    width = hi - lo
    safe = np.where(width > 0, width, 1.0)
    y = np.mod(x - lo, 2.0 * safe)
    y = np.where(y > safe, 2.0 * safe - y, y)
    return np.where(width > 0, lo + y, lo)


def score(values, feasible):
    """Larger is better; infeasible and NaN get -inf."""
    return np.where(feasible & ~np.isnan(values), values, -np.inf)


def survivors(pop, values, feasible):
    """Refill the infeasible slots of each run (``[B, N, ...]``) with copies of feasible ones."""
    b, n = values.shape
    ok = feasible & ~np.isnan(values)
    count = ok.sum(-1, keepdims=True)
    rank_bad = np.cumsum(~ok, -1) - 1
    # rows of the feasible genomes, in order, per run: stable argsort of "not ok"
    feasible_rows = np.argsort(~ok, axis=-1, kind="stable")
    pick = np.take_along_axis(feasible_rows, rank_bad % np.maximum(count, 1), -1)
    src = np.where(ok | (count == 0), np.arange(n), pick)
    rows = np.arange(b)[:, None]
    return pop[rows, src], values[rows, src], ok[rows, src]


class GAResult:
    def __init__(self, best_genome, best_fitness, best_feasible, population, fitness, feasible,
                 history, evaluations, init_seconds=None):
        self.init_seconds = init_seconds  # wall time of the initial population
        self.best_genome, self.best_fitness, self.best_feasible = (
            best_genome, best_fitness, best_feasible)
        self.population, self.fitness, self.feasible = population, fitness, feasible
        self.history, self.evaluations = history, evaluations


def _evaluate(pb, flat):
    """Evaluate ``[B, M, D]`` genomes in one vectorised call."""
    b, m, d = flat.shape
    v, ok = fitness(pb, flat.reshape(b * m, d))
    return v.reshape(b, m), ok.reshape(b, m)


def _update_best(best, pop, values, feasible):
    g, f, has = best
    s = score(values, feasible)
    i = np.argmax(s, -1)
    rows = np.arange(s.shape[0])
    top = s[rows, i]
    better = top > np.where(has, f, -np.inf)
    g = np.where(better[:, None], pop[rows, i], g)
    f = np.where(better, values[rows, i], f)
    return g, f, has | better


def run_ga(pb: NumpyGrasp, num_generations: int, seed: int = 0, batch: int = 1,
           cfg: GAConfig | None = None, record_history: bool = True) -> GAResult:
    """Run ``batch`` independent searches of ``num_generations`` generations (vectorised).

    Returns a :class:`GAResult` whose arrays have a leading ``[batch]`` axis; ``history`` is a
    ``[num_generations, batch]`` array of the best feasible fitness so far.
    """
    t_start = time.perf_counter()
    cfg = GAConfig() if cfg is None else cfg
    rng = np.random.default_rng(seed)
    dt = pb.dtype
    f_count, j_count = pb.lower.shape
    d = f_count * j_count
    lo, hi = pb.lower.reshape(d), pb.upper.reshape(d)
    width = hi - lo
    n, e, k = cfg.population_size, cfg.num_elites, cfg.tournament_size
    p = n - e
    rows = np.arange(batch)

    # initial population: uniform, infeasible draws redrawn up to init_rounds times
    pop = (lo + rng.random((batch, n, d), dtype=dt) * width).astype(dt)
    values, feasible = _evaluate(pb, pop)
    for _ in range(cfg.init_rounds):
        fresh = (lo + rng.random((batch, n, d), dtype=dt) * width).astype(dt)
        v2, ok2 = _evaluate(pb, fresh)
        bad = ~(feasible & ~np.isnan(values))
        pop = np.where(bad[..., None], fresh, pop)
        values = np.where(bad, v2, values)
        feasible = np.where(bad, ok2, feasible)
    evaluations = n * (1 + cfg.init_rounds)
    pop, values, feasible = survivors(pop, values, feasible)
    best = (pop[:, 0].copy(), np.full(batch, -np.inf, dt), np.zeros(batch, bool))
    best = _update_best(best, pop, values, feasible)
    history = np.zeros((num_generations, batch), dt) if record_history else None
    init_seconds = time.perf_counter() - t_start
    node = np.arange(j_count)

    for gen in range(num_generations):
        s = score(values, feasible)                                   # [B, N]
        # tournament selection: 2 parents per child pair
        entrants = rng.integers(0, n, (batch, p, 2, k))
        es = s[rows[:, None, None, None], entrants]
        winner = np.take_along_axis(entrants, np.argmax(es, -1)[..., None], -1)[..., 0]
        parents = pop[rows[:, None, None], winner]                    # [B, p, 2, D]
        pa, pb_ = parents[:, :, 0], parents[:, :, 1]
        # subtree crossover: one random finger, from a random joint to the fingertip
        finger = rng.integers(0, f_count, (batch, p))
        cut = rng.integers(0, j_count, (batch, p))
        mask = ((np.arange(f_count) == finger[..., None])[..., None]
                & (node >= cut[..., None, None]))                     # [B, p, F, J]
        mask = mask.reshape(batch, p, d) & (rng.random((batch, p, 1)) < cfg.crossover_rate)
        children = np.stack([np.where(mask, pb_, pa), np.where(mask, pa, pb_)], axis=2)
        # Gaussian mutation + reflection
        mutate = rng.random((batch, p, 2, d), dtype=dt) < cfg.mutation_rate
        step = (mutation_scale(cfg, gen) * width).astype(dt)
        noise = rng.standard_normal((batch, p, 2, d), dtype=dt)
        children = np.where(mutate, children + step * noise, children)
        children = reflect(children, lo, hi).astype(dt).reshape(batch, 2 * p, d)
        # evaluate both siblings, keep the better one
        cv, cok = _evaluate(pb, children)
        cs = score(cv, cok).reshape(batch, p, 2)
        pick = 2 * np.arange(p) + (cs[..., 1] > cs[..., 0])
        children = np.take_along_axis(children, pick[..., None], 1)
        cv = np.take_along_axis(cv, pick, 1)
        cok = np.take_along_axis(cok, pick, 1)
        # elites + children, infeasible slots refilled
        elite = np.argsort(-s, axis=-1, kind="stable")[:, :e]
        pop = np.concatenate([pop[rows[:, None], elite], children], 1)
        values = np.concatenate([values[rows[:, None], elite], cv], 1)
        feasible = np.concatenate([feasible[rows[:, None], elite], cok], 1)
        pop, values, feasible = survivors(pop, values, feasible)
        best = _update_best(best, pop, values, feasible)
        evaluations += 2 * p
        if record_history:
            history[gen] = best[1]
    return GAResult(best[0], best[1], best[2], pop, values, feasible, history, evaluations,
                    init_seconds)
