"""Independent float64 reference computations for the grasp-model tests (numpy/scipy only)."""

from __future__ import annotations

import numpy as np
from scipy.integrate import quad
from scipy.spatial.transform import Rotation


def disc_rect_area_quad(r, x0, x1, y0, y1):
    """Area of disc(0, r) ∩ [x0,x1]×[y0,y1]: chord length analytically, quadrature in x."""
    lo, hi = max(x0, -r), min(x1, r)
    if r <= 0 or hi <= lo:
        return 0.0

    def chord(x):
        c = np.sqrt(max(r * r - x * x, 0.0))
        return max(0.0, min(c, y1) - max(-c, y0))

    # kinks where the circle height crosses y0 or y1, and at x = 0
    pts = [0.0]
    for y in (y0, y1):
        if abs(y) < r:
            xk = np.sqrt(r * r - y * y)
            pts += [xk, -xk]
    pts = sorted(p for p in pts if lo < p < hi)
    edges = [lo, *pts, hi]
    total = 0.0
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        v, _ = quad(chord, a, b, epsabs=1e-14, epsrel=1e-12, limit=200)
        total += v
    return total


def sphere_area_ref(size, position, rotation, center, radius):
    """Surface area of the box inside the ball, face by face, in float64."""
    h = np.asarray(size, float) / 2
    p = np.asarray(rotation, float).T @ (np.asarray(center, float) - np.asarray(position, float))
    total = 0.0
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for s in (1.0, -1.0):
            d = p[a] - s * h[a]
            rho2 = radius**2 - d**2
            if rho2 <= 0:
                continue
            total += disc_rect_area_quad(np.sqrt(rho2), -h[b] - p[b], h[b] - p[b],
                                         -h[c] - p[c], h[c] - p[c])
    return total


def fk_reference(base_positions, base_rotations, axes, offsets, tip_offset, q):
    """Joint positions [F, J, 3] and tips [F, 3] with 4x4 homogeneous matrices (float64)."""
    base_positions = np.asarray(base_positions, float)
    f, j = np.asarray(q).shape
    joints = np.zeros((f, j, 3))
    tips = np.zeros((f, 3))
    for i in range(f):
        t = np.eye(4)
        t[:3, :3] = np.asarray(base_rotations[i], float)
        t[:3, 3] = base_positions[i]
        for k in range(j):
            trans = np.eye(4)
            trans[:3, 3] = offsets[i][k]
            t = t @ trans
            joints[i, k] = t[:3, 3]
            ax = np.asarray(axes[i][k], float)
            rot = np.eye(4)
            rot[:3, :3] = Rotation.from_rotvec(ax / np.linalg.norm(ax) * q[i][k]).as_matrix()
            t = t @ rot
        tips[i] = (t @ np.append(np.asarray(tip_offset[i], float), 1.0))[:3]
    return joints, tips


def segment_distance_ref(p1, q1, p2, q2):
    """Exact min distance between segments: min of a convex quadratic over [0,1]^2 (float64)."""
    p1, q1, p2, q2 = (np.asarray(v, float) for v in (p1, q1, p2, q2))
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2

    def dist(s, t):
        return np.linalg.norm(p1 + s * d1 - p2 - t * d2)

    cands = []
    a, e, b = d1 @ d1, d2 @ d2, d1 @ d2
    c, f = d1 @ r, d2 @ r
    det = a * e - b * b
    if det > 1e-14 * max(a * e, 1e-300):
        s = (b * f - c * e) / det
        t = (a * f - b * c) / det
        if 0 <= s <= 1 and 0 <= t <= 1:
            cands.append(dist(s, t))
    for s in (0.0, 1.0):  # edges: fix s, optimise t
        t = np.clip(((p1 + s * d1 - p2) @ d2) / e, 0, 1) if e > 0 else 0.0
        cands.append(dist(s, t))
    for t in (0.0, 1.0):
        s = np.clip(((p2 + t * d2 - p1) @ d1) / a, 0, 1) if a > 0 else 0.0
        cands.append(dist(s, t))
    return min(cands)


def triangle_angles_ref(a, b, c):
    """Angles at a, b, c by the law of cosines (float64)."""
    a, b, c = (np.asarray(v, float) for v in (a, b, c))
    la, lb, lc = np.linalg.norm(b - c), np.linalg.norm(c - a), np.linalg.norm(a - b)
    alpha = np.arccos(np.clip((lb**2 + lc**2 - la**2) / (2 * lb * lc), -1, 1))
    beta = np.arccos(np.clip((la**2 + lc**2 - lb**2) / (2 * la * lc), -1, 1))
    return np.array([alpha, beta, np.pi - alpha - beta])


def random_rotations(n, seed):
    return Rotation.random(n, random_state=seed).as_matrix()


# ----------------------------------------------------------------------------- primitives


def shape_patches(kind, dims):
    """Parametrised surface patches of a primitive in its object frame (float64): a list of
    ``(fn(u, v) -> [..., 3], area_element(u, v) -> [...], (u0, u1), (v0, v1))``."""
    two_pi = 2 * np.pi
    if kind in ("sphere", "ellipsoid"):
        a = np.broadcast_to(np.asarray(dims, float), (3,))

        def fn(t, f):
            return np.stack([a[0] * np.sin(t) * np.cos(f), a[1] * np.sin(t) * np.sin(f),
                             a[2] * np.cos(t)], -1)

        def el(t, f):
            dt = np.stack([a[0] * np.cos(t) * np.cos(f), a[1] * np.cos(t) * np.sin(f),
                           -a[2] * np.sin(t)], -1)
            df = np.stack([-a[0] * np.sin(t) * np.sin(f), a[1] * np.sin(t) * np.cos(f),
                           0 * t], -1)
            return np.linalg.norm(np.cross(dt, df), axis=-1)

        return [(fn, el, (0, np.pi), (0, two_pi))]
    r, height = dims
    h = height / 2
    side = (lambda z, f: np.stack([r * np.cos(f), r * np.sin(f), z], -1),
            lambda z, f: r + 0 * z, (-h, h), (0, two_pi))
    if kind == "cylinder":
        caps = [(lambda p, f, s=s: np.stack([p * np.cos(f), p * np.sin(f), s * h + 0 * p], -1),
                 lambda p, f: p, (0, r), (0, two_pi)) for s in (1.0, -1.0)]
        return [side, *caps]
    caps = [(lambda t, f, s=s: np.stack([r * np.sin(t) * np.cos(f), r * np.sin(t) * np.sin(f),
                                         s * (h + r * np.cos(t))], -1),
             lambda t, f: r * r * np.sin(t), (0, np.pi / 2), (0, two_pi)) for s in (1.0, -1.0)]
    return [side, *caps]


def patch_area_in_ball_ref(patches, centre, radius, n=(400, 1200)):
    """Area of the surface patches inside the ball, midpoint rule of the exact area element
    times the exact inside indicator on an ``n`` parameter grid per patch (float64)."""
    c = np.asarray(centre, float)
    total = 0.0
    for fn, el, (u0, u1), (v0, v1) in patches:
        du, dv = (u1 - u0) / n[0], (v1 - v0) / n[1]
        u = u0 + (np.arange(n[0]) + 0.5) * du
        v = v0 + (np.arange(n[1]) + 0.5) * dv
        uu, vv = np.meshgrid(u, v, indexing="ij")
        inside = np.sum((fn(uu, vv) - c) ** 2, -1) <= radius**2
        total += np.sum(el(uu, vv) * inside) * du * dv
    return total


def closest_point_ref(patches, x, n=(120, 240)):
    """Closest surface point of patches to ``x`` (dense samples, then L-BFGS-B), float64."""
    from scipy.optimize import minimize

    x = np.asarray(x, float)
    best, best_d = None, np.inf
    for fn, _, (u0, u1), (v0, v1) in patches:
        uu, vv = np.meshgrid(np.linspace(u0, u1, n[0]), np.linspace(v0, v1, n[1]),
                             indexing="ij")
        d = np.sum((fn(uu, vv) - x) ** 2, -1)
        i = np.unravel_index(np.argmin(d), d.shape)
        res = minimize(lambda q, fn=fn: np.sum((fn(q[0], q[1]) - x) ** 2), [uu[i], vv[i]],
                       method="L-BFGS-B", bounds=[(u0, u1), (v0, v1)],
                       options={"ftol": 1e-15, "gtol": 1e-12})
        if res.fun < best_d:
            best, best_d = fn(res.x[0], res.x[1]), res.fun
    return best, np.sqrt(best_d)


# ----------------------------------------------------------------------------- meshes


def _disc_triangle_2d(r2, a, b, c):
    """Exact area of disc(0, sqrt(r2)) ∩ 2-D triangles ``a, b, c [N, 2]`` (float64): the sum
    over the edges of the signed area of disc ∩ (0, p, q)."""
    total = np.zeros(len(a))
    r = np.sqrt(r2)
    for p, q in ((a, b), (b, c), (c, a)):
        d = q - p
        qa = np.sum(d * d, 1)
        qb = np.sum(p * d, 1)
        qc = np.sum(p * p, 1) - r2
        disc = qb * qb - qa * qc
        root = np.sqrt(np.maximum(disc, 0))
        t0 = np.where(disc > 0, np.clip((-qb - root) / qa, 0, 1), 1.0)
        t1 = np.where(disc > 0, np.clip((-qb + root) / qa, 0, 1), 1.0)
        p0, p1 = p + t0[:, None] * d, p + t1[:, None] * d

        def ang(u, v):
            cr = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
            dt = np.sum(u * v, 1)
            return np.where((np.abs(cr) + np.abs(dt)) > 0, np.arctan2(cr, dt), 0.0)

        total += 0.5 * r * r * (ang(p, p0) + ang(p1, q)) \
            + 0.5 * (p0[:, 0] * p1[:, 1] - p0[:, 1] * p1[:, 0])
    return np.abs(total)


def mesh_sphere_area_ref(triangles, centre, radius):
    """Exact surface area of triangles ``[T, 3, 3]`` inside a ball (float64): per triangle
    the disc of radius ``sqrt(R^2 - d^2)`` in its plane ∩ the triangle."""
    tri = np.asarray(triangles, float)
    c = np.asarray(centre, float)
    o = tri[:, 0]
    e1 = tri[:, 1] - o
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    n = np.cross(tri[:, 1] - o, tri[:, 2] - o)
    n /= np.linalg.norm(n, axis=1)[:, None]
    e2 = np.cross(n, e1)
    d = np.sum((c - o) * n, 1)
    r2 = radius**2 - d * d
    hit = r2 > 0
    if not np.any(hit):
        return 0.0
    proj = lambda v: np.stack([np.sum((v - c) * e1, 1), np.sum((v - c) * e2, 1)], 1)[hit]
    return float(np.sum(_disc_triangle_2d(r2[hit], proj(tri[:, 0]), proj(tri[:, 1]),
                                          proj(tri[:, 2]))))


def point_triangle_distance_ref(points, triangles):
    """Exact distance ``[P]`` from points to the nearest of triangles ``[T, 3, 3]`` (float64,
    Ericson's closest point on a triangle by Voronoi regions, brute force)."""
    tri = np.asarray(triangles, float)
    out = np.empty(len(points))
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    for i, p in enumerate(np.asarray(points, float)):
        ap, bp, cp = p - a, p - b, p - c
        d1, d2 = np.sum(ab * ap, 1), np.sum(ac * ap, 1)
        d3, d4 = np.sum(ab * bp, 1), np.sum(ac * bp, 1)
        d5, d6 = np.sum(ab * cp, 1), np.sum(ac * cp, 1)
        va = d3 * d6 - d5 * d4
        vb = d5 * d2 - d1 * d6
        vc = d1 * d4 - d3 * d2
        denom = np.where(va + vb + vc == 0, 1e-300, va + vb + vc)
        v, w = vb / denom, vc / denom
        q = a + v[:, None] * ab + w[:, None] * ac                          # interior
        with np.errstate(divide="ignore", invalid="ignore"):
            cases = [
                ((d1 <= 0) & (d2 <= 0), a),
                ((d3 >= 0) & (d4 <= d3), b),
                ((d6 >= 0) & (d5 <= d6), c),
                ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + (d1 / (d1 - d3))[:, None] * ab),
                ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + (d2 / (d2 - d6))[:, None] * ac),
                ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
                 b + ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[:, None] * (c - b)),
            ]
        done = np.zeros(len(tri), bool)
        for cond, val in cases:
            use = cond & ~done
            q = np.where(use[:, None], val, q)
            done |= use
        out[i] = np.sqrt(np.min(np.sum((p - q) ** 2, 1)))
    return out
