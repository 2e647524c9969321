"""Literature grasp-quality metrics as batched, jit/vmap-able fitness terms.

Contents
--------
* Contacts of the fingertips on the object (:func:`grasp_contacts`, through the object
  interface of :mod:`jaxgrasp.objects`; :func:`contacts_from_box` for raw box arrays).
* The contact model (:class:`ContactModel`: Coulomb friction ``mu``, soft-finger torsional
  friction ``gamma``, torque scale ``L``), contact frames and the grasp matrix ``G``.
* The Ferrari--Canny epsilon (Q1) of the grasp wrench space in a *signed* form
  (:func:`epsilon_quality`): the radius of the largest origin-centred ball inside the wrench
  hull when the grasp is force-closure, and minus the distance from the origin to the hull
  otherwise.  It is continuous in the contacts, which makes it usable as a fitness.
* Force closure (:func:`force_closure`) and the minimum singular value of the grasp matrix
  (:func:`min_singular_value`).

Conventions (see ``docs/metrics.md``): inches, radians, float32.  Contact normals point INTO
the object (the direction of the normal force the finger applies).  Wrenches are
``w = [f ; tau / L]`` with the torque taken about ``center`` (the object centre) and divided by
the torque scale ``L`` (inches), so that force and torque rows are commensurate.  Every contact
contributes its friction-cone section at unit normal force (the L1 / "sum" grasp wrench space of
Ferrari & Canny).

The ``ContactModel`` is static configuration: its ``soft_finger`` and ``num_cone_edges`` fields
decide array shapes, so pass it by closure (``functools.partial``) or as a static argument when
jitting; ``friction``, ``torsional`` and ``torque_scale`` are only used arithmetically.

Signed Q1 as a support function
-------------------------------
For the wrench set ``W`` (convex hull of all active contacts' unit-normal-force wrench sets) and
``h(u) = max_{w in W} u.w`` its support function, ``min_{|u|=1} h(u)`` is

* the inscribed radius of ``W`` about the origin when the origin is inside ``W``, and
* ``-dist(0, W)`` when it is not, because ``dist(0, W) = max_{|u|<=1} -h(u)`` (minimax
  duality for the min-norm point), attained on the sphere when the distance is positive.

For one contact with wrench map ``G_c = [t1, t2, n, (tors)]`` (columns, see
:func:`grasp_matrix`) and ``g = G_c^T u = (b1, b2, a, t)``, the circular soft-finger cone
``{|f_t| <= mu f_n, |m_n| <= gamma f_n, f_n = 1}`` has support ``a + mu*|(b1, b2)| + gamma*|t|``.
Sampling ``u`` gives an upper bound on the minimum; a few projected descent steps on the sphere
tighten it.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.geometry import safe_normalize
from jaxgrasp.objects import box_contacts as contacts_from_box  # the metrics' name
from jaxgrasp.objects import box_face_margins as face_margins  # the metrics' name
from jaxgrasp.units import INCHES_PER_METRE

__all__ = [
    "ContactModel",
    "DEFAULT_MODEL",
    "DEXGRASPBENCH_TORSIONAL_IN",
    "DEFAULT_NUM_DIRECTIONS",
    "EMPTY_Q1",
    "box_torque_scale",
    "contact_frames",
    "grasp_matrix",
    "smallest_eigenpair",
    "min_singular_value",
    "primitive_wrenches",
    "wrench_directions",
    "support_function",
    "epsilon_quality",
    "force_closure",
    "contacts_from_box",
    "epsilon_term",
    "grasp_isotropy_term",
    "grasp_contacts",
    "epsilon_from_context",
    "isotropy_from_context",
    "fingertip_jacobians",
    "squeeze_response",
    "squeeze_from_context",
    "squeeze_rotation_from_context",
    "face_margins",
    "face_margin_from_context",
    "FITNESS_NUM_DIRECTIONS",
    "FITNESS_REFINE_STARTS",
    "FITNESS_REFINE_STEPS",
    "SQUEEZE_DEPTH_IN",
    "SQUEEZE_DAMPING_IN",
    "SQUEEZE_TORSION_LEVER_IN",
    "SQUEEZE_ITERATIONS",
    "SQUEEZE_MAX_ROTATION",
    "FACE_MARGIN_CAP",
]

Array = jax.Array

#: DexGraspBench's MuJoCo torsional friction (0.02 m, a length) in inches (= 0.787 in).
DEXGRASPBENCH_TORSIONAL_IN = 0.02 * INCHES_PER_METRE
#: Default number of sampled wrench directions for the support-function Q1.
DEFAULT_NUM_DIRECTIONS = 512
#: Value of Q1 when no contact is active (below any one-contact value when ``L >= |p - c|``).
EMPTY_Q1 = -2.0

_BIG = 1e30
_TINY = 1e-30


def _normalize(v: Array) -> Array:
    """Unit vectors along the last axis; below ``|v|^2 = 1e-24`` zero."""
    return safe_normalize(v, eps=1e-24)


class ContactModel(NamedTuple):
    """Static contact model.

    Attributes:
        friction: Coulomb coefficient ``mu`` (dimensionless); default 0.6 as DexGraspBench
            (sliding friction).
        torsional: soft-finger torsional coefficient ``gamma`` (inches): the moment about the
            normal is bounded by ``gamma * f_n``.  Default 0.02 m = 0.787 in, DexGraspBench's
            MuJoCo torsional friction converted to inches.
        num_cone_edges: edges of the polyhedral (inscribed) friction cone used by
            :func:`primitive_wrenches` and by ``epsilon_quality(..., polyhedral=True)``.
        torque_scale: ``L`` (inches) dividing torques in wrenches; default 1.0 in.  Use
            :func:`box_torque_scale` (the box half-diagonal) for object-relative scaling.
        soft_finger: add the torsional-friction column (``k = 4`` columns per contact instead
            of 3).  Default True (the paper assumes soft fingers; DexGraspBench uses condim 4).
    """

    friction: float = 0.6
    torsional: float = DEXGRASPBENCH_TORSIONAL_IN
    num_cone_edges: int = 8
    torque_scale: float = 1.0
    soft_finger: bool = True

    @property
    def columns_per_contact(self) -> int:
        """``k``: 4 for a soft finger, 3 for a point contact with friction."""
        return 4 if self.soft_finger else 3


DEFAULT_MODEL = ContactModel()


def box_torque_scale(half_extents: Array) -> Array:
    """Torque scale ``L`` for a box: its half-diagonal ``|half_extents|`` (inches), the largest
    distance from the centre to the surface, so that ``|tau| / L <= |f|``.  ``[3] -> []``."""
    return jnp.linalg.norm(jnp.asarray(half_extents, jnp.float32))


def contact_frames(normals: Array) -> Array:
    """Right-handed orthonormal contact frames.

    Args:
        normals: ``[..., 3]`` contact normals (normalised here; a zero normal gives a finite,
            non-orthonormal frame rather than NaN).

    Returns:
        ``[..., 3, 3]`` frames whose COLUMNS are ``(t1, t2, n)``: ``frames @ [f_t1, f_t2, f_n]``
        is the force in world coordinates.  Branch-free construction of Duff et al. (2017),
        finite for every unit normal (discontinuous only where ``n_z`` changes sign).
    """
    n = _normalize(jnp.asarray(normals, jnp.float32))
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    s = jnp.where(z >= 0.0, 1.0, -1.0)
    a = -1.0 / (s + z)
    b = x * y * a
    t1 = jnp.stack([1.0 + s * x * x * a, s * b, -s * x], axis=-1)
    t2 = jnp.stack([b, s + y * y * a, -y], axis=-1)
    return jnp.stack([t1, t2, n], axis=-1)


def _contact_maps(points, normals, center, model: ContactModel):
    """Per-contact wrench maps ``[C, 6, k]``: column j maps the j-th local force component."""
    points = jnp.asarray(points, jnp.float32)
    center = jnp.asarray(center, jnp.float32)
    frames = contact_frames(normals)  # [C, 3, 3] columns t1, t2, n
    r = points - center  # [C, 3]
    dirs = jnp.swapaxes(frames, -1, -2)  # [C, 3(col), 3(xyz)]
    torques = jnp.cross(r[:, None, :], dirs) / model.torque_scale  # [C, 3, 3]
    cols = jnp.concatenate([dirs, torques], axis=-1)  # [C, 3, 6]
    if model.soft_finger:
        n = frames[..., 2]
        tors = jnp.concatenate([jnp.zeros_like(n), n / model.torque_scale], axis=-1)
        cols = jnp.concatenate([cols, tors[:, None, :]], axis=1)  # [C, 4, 6]
    return jnp.swapaxes(cols, -1, -2)  # [C, 6, k]


def grasp_matrix(
    points: Array,
    normals: Array,
    center: Array,
    model: ContactModel = DEFAULT_MODEL,
    active: Array | None = None,
    scaled: bool = False,
) -> Array:
    """Grasp matrix ``G`` mapping local contact forces to object wrenches.

    Args:
        points: ``[C, 3]`` contact points (in).
        normals: ``[C, 3]`` inward unit normals.
        center: ``[3]`` torque reference point (object centre, in).
        model: contact model (static).
        active: optional ``[C]`` bool; inactive contacts get zero columns.
        scaled: if True, multiply the tangential columns by ``mu`` and the torsional column by
            ``gamma``, so that the columns span exactly the wrenches the friction model can
            produce (a frictionless model then has rank <= C).

    Returns:
        ``[6, C*k]`` with ``k = 4`` (soft finger) or 3; contact ``c`` owns columns
        ``c*k ... c*k+k-1`` = ``(t1, t2, n[, torsion])``, each ``[d ; (p - center) x d / L]``
        (torsion: ``[0 ; n / L]``).  Wrenches are ``[force (lbf-like units); torque / L]``.
    """
    maps = _contact_maps(points, normals, center, model)  # [C, 6, k]
    if scaled:
        mu = jnp.asarray(model.friction, jnp.float32)
        s = [mu, mu, jnp.ones_like(mu)]
        if model.soft_finger:
            s.append(jnp.asarray(model.torsional, jnp.float32) * jnp.ones_like(mu))
        maps = maps * jnp.stack(s)
    if active is not None:
        maps = jnp.where(jnp.asarray(active)[:, None, None], maps, 0.0)
    c, _, k = maps.shape
    return jnp.transpose(maps, (1, 0, 2)).reshape(6, c * k)


def smallest_eigenpair(a: Array, sweeps: int = 8) -> tuple[Array, Array]:
    """Smallest eigenvalue ``[...]`` and a unit eigenvector ``[..., n]`` of symmetric
    ``a [..., n, n]`` (small static ``n``) by cyclic Jacobi rotations in plain arithmetic.

    No LAPACK call: on XLA:CPU two batched ``eigh`` custom calls that run at the same time
    each wait for their sub-tasks in the intra-op thread pool, and with 2 threads both can
    wait forever.
    ``sweeps`` sweeps of ``n (n - 1) / 2`` rotations each; Jacobi converges quadratically, and
    8 sweeps reach float32 precision for ``n = 6`` (tests compare with float64 LAPACK).
    """
    a = jnp.asarray(a)
    n = a.shape[-1]
    A = [[a[..., i, j] for j in range(n)] for i in range(n)]
    one, zero = jnp.ones_like(A[0][0]), jnp.zeros_like(A[0][0])
    V = [[one if i == j else zero for j in range(n)] for i in range(n)]
    def sweep(_, AV):
        A, V = [list(row) for row in AV[0]], [list(row) for row in AV[1]]
        for p in range(n):
            for q in range(p + 1, n):
                apq, d = A[p][q], A[q][q] - A[p][p]
                # t = tan(phi) of the rotation that zeroes a_pq (the smaller root), written
                # without dividing by a_pq: t = sign(d) 2 a_pq / (|d| + sqrt(d^2 + 4 a_pq^2))
                den = jnp.abs(d) + jnp.sqrt(d * d + 4.0 * apq * apq)
                t = jnp.where(d >= 0, 2.0, -2.0) * apq / jnp.maximum(den, _TINY)
                c = jax.lax.rsqrt(1.0 + t * t)
                sn = t * c
                tau = sn / (1.0 + c)
                app, aqq = A[p][p] - t * apq, A[q][q] + t * apq
                for r in range(n):
                    if r in (p, q):
                        continue
                    arp, arq = A[r][p], A[r][q]
                    A[r][p] = A[p][r] = arp - sn * (arq + tau * arp)
                    A[r][q] = A[q][r] = arq + sn * (arp - tau * arq)
                A[p][p], A[q][q], A[p][q], A[q][p] = app, aqq, zero, zero
                for r in range(n):
                    vrp, vrq = V[r][p], V[r][q]
                    V[r][p] = vrp - sn * (vrq + tau * vrp)
                    V[r][q] = vrq + sn * (vrp - tau * vrq)
            # stored after every row of rotations: otherwise XLA fuses the whole chain and
            # recomputes shared producers inside every consumer (compile time explodes)
            A, V = jax.lax.optimization_barrier((A, V))
        return A, V

    A, V = jax.lax.fori_loop(0, sweeps, sweep, (A, V))
    diag = jnp.stack([A[i][i] for i in range(n)], axis=-1)
    k = jnp.argmin(diag, axis=-1)
    vecs = jnp.stack([jnp.stack(row, axis=-1) for row in V], axis=-2)  # [..., n, n] columns
    vec = jnp.take_along_axis(vecs, k[..., None, None], axis=-1)[..., 0]
    return jnp.min(diag, axis=-1), vec


def min_singular_value(G: Array) -> Array:
    """Smallest singular value of a ``[6, N]`` matrix (``[] float32``), via the smallest
    eigenvalue of ``G G^T`` (:func:`smallest_eigenpair`) clamped at 0 (zero when
    ``rank(G) < 6``; ``N < 6`` is allowed)."""
    G = jnp.asarray(G, jnp.float32)
    lam = smallest_eigenpair(G @ G.T)[0]
    lam = jnp.maximum(lam, 0.0)
    pos = lam > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, lam, 1.0)), 0.0)


def _edge_angles(model: ContactModel) -> np.ndarray:
    m = int(model.num_cone_edges)
    return 2.0 * np.pi * np.arange(m) / m


def primitive_wrenches(
    points: Array, normals: Array, center: Array, model: ContactModel = DEFAULT_MODEL
) -> Array:
    """Primitive wrenches of the polyhedral cone (unit normal force).

    Edge ``e`` of contact ``c`` is the force ``n + mu (cos th_e t1 + sin th_e t2)``,
    ``th_e = 2 pi e / num_cone_edges`` (the polygon is inscribed in the circular cone).  For a
    soft finger each edge is paired with torsion ``+gamma`` and ``-gamma`` (the vertices of
    disc x interval), giving ``m = 2 * num_cone_edges`` wrenches per contact, else
    ``m = num_cone_edges``.

    Returns:
        ``[C*m, 6]``, contact-major (rows ``c*m ... c*m+m-1`` belong to contact ``c``).
    """
    maps = _contact_maps(points, normals, center, model)  # [C, 6, k]
    th = _edge_angles(model)
    mu = jnp.asarray(model.friction, jnp.float32)
    ones = jnp.ones(th.shape, jnp.float32)
    f = jnp.stack([mu * jnp.cos(th), mu * jnp.sin(th), ones], axis=-1)  # [E, 3]
    if model.soft_finger:
        g = jnp.asarray(model.torsional, jnp.float32)
        f = jnp.concatenate(
            [
                jnp.concatenate([f, g * ones[:, None]], axis=-1),
                jnp.concatenate([f, -g * ones[:, None]], axis=-1),
            ],
            axis=0,
        )  # [2E, 4]
    w = jnp.einsum("cdk,ek->ced", maps, f)  # [C, m, 6]
    return w.reshape(-1, 6)


@functools.lru_cache(maxsize=16)
def _fixed_directions(num: int, seed: int) -> np.ndarray:
    """``num`` well-spread unit vectors of R^6: the 12 signed axes plus points spread by a few
    repulsion iterations from a seeded Gaussian sample (deterministic; NumPy, cached)."""
    axes = np.concatenate([np.eye(6), -np.eye(6)])
    if num <= 12:
        return axes[:num].astype(np.float32)
    rng = np.random.default_rng(seed)
    free = rng.standard_normal((num - 12, 6))
    free /= np.linalg.norm(free, axis=1, keepdims=True)
    for _ in range(30):  # Riesz-energy (s = 6) repulsion against all points, projected
        pts = np.concatenate([axes, free])
        diff = free[:, None, :] - pts[None, :, :]
        d2 = np.sum(diff * diff, axis=-1) + 1e-12
        d2[np.arange(len(free)), 12 + np.arange(len(free))] = np.inf
        force = np.sum(diff / d2[..., None] ** 4, axis=1)
        force -= np.sum(force * free, axis=1, keepdims=True) * free
        fn = np.linalg.norm(force, axis=1, keepdims=True) + 1e-30
        free = free + 0.05 * force / fn * np.sqrt(np.min(d2, axis=1, keepdims=True))
        free /= np.linalg.norm(free, axis=1, keepdims=True)
    return np.concatenate([axes, free]).astype(np.float32)


def wrench_directions(num: int = DEFAULT_NUM_DIRECTIONS, key: Array | None = None, seed: int = 0):
    """Unit wrench directions ``[num, 6]`` (float32) for the support-function Q1.

    With ``key=None`` a fixed, deterministic, well-spread set (the 12 signed axes plus
    repulsion-spread points, seeded by ``seed``); with a JAX ``key`` the 12 axes plus normalised
    Gaussian samples (traceable).
    """
    if key is None:
        return jnp.asarray(_fixed_directions(int(num), int(seed)))
    axes = jnp.concatenate([jnp.eye(6), -jnp.eye(6)])[: min(num, 12)]
    g = jax.random.normal(key, (max(num - 12, 0), 6), jnp.float32)
    return jnp.concatenate([axes, _normalize(g)], axis=0)


def _support_values(u, maps, model: ContactModel, active, polyhedral: bool, eps2=None):
    """Per-contact support values ``[..., C]`` (inactive contacts: ``-1e30``).

    ``eps2`` (not None) smooths ``|b|`` and ``|t|`` as ``sqrt(x^2 + eps2)`` (used only for descent
    directions; reported values always use ``eps2 = None``)."""
    g = jnp.einsum("...d,cdk->...ck", u, maps)  # one matmul: [..., C, k]
    b1, b2, a = g[..., 0], g[..., 1], g[..., 2]
    mu = jnp.asarray(model.friction, jnp.float32)
    if polyhedral:
        th = _edge_angles(model)
        proj = b1[..., None] * np.cos(th) + b2[..., None] * np.sin(th)  # [..., C, E]
        s = a[..., None] + mu * proj
    else:
        s = (a + mu * jnp.sqrt(b1 * b1 + b2 * b2 + (_TINY if eps2 is None else eps2)))[..., None]
    if model.soft_finger:
        t = g[..., 3:4]
        tors = jnp.abs(t) if eps2 is None else jnp.sqrt(t * t + eps2)
        s = s + jnp.asarray(model.torsional, jnp.float32) * tors
    return jnp.where(active[:, None], s, -_BIG)  # [..., C, E or 1]


def support_function(
    points: Array,
    normals: Array,
    center: Array,
    directions: Array,
    model: ContactModel = DEFAULT_MODEL,
    mask: Array | None = None,
    polyhedral: bool = False,
) -> Array:
    """Support function ``h(u)`` of the grasp wrench set for each direction: ``[M] float32``.

    ``directions`` is ``[M, 6]`` (unit rows, not checked); inactive contacts (``mask`` False)
    are excluded; with no active contact the value is ``-1e30``.  ``polyhedral`` uses the
    inscribed ``num_cone_edges`` cone (the set of :func:`primitive_wrenches`), else the exact
    circular cone."""
    maps = _contact_maps(points, normals, center, model)
    active = jnp.ones(maps.shape[0], bool) if mask is None else jnp.asarray(mask, bool)
    s = _support_values(jnp.asarray(directions, jnp.float32), maps, model, active, polyhedral)
    return jnp.max(s, axis=(-2, -1))


def epsilon_quality(
    points: Array,
    normals: Array,
    center: Array,
    model: ContactModel = DEFAULT_MODEL,
    directions: Array | None = None,
    mask: Array | None = None,
    *,
    polyhedral: bool = False,
    refine_starts: int = 16,
    refine_steps: int = 32,
    empty_value: float = EMPTY_Q1,
) -> Array:
    """Signed Ferrari--Canny epsilon (Q1), support-function form: ``[] float32``.

    ``Q1 = min_{|u|=1} h(u)``: the radius of the largest origin-centred ball in the wrench hull
    (> 0, force closure), or minus the distance from the origin to the hull (<= 0).  Computed
    as the minimum of ``h`` over ``directions`` plus two candidates from the least singular
    vector of the friction-scaled grasp matrix (exact 0 for rank-deficient grasps), then
    ``refine_steps`` Riemannian gradient steps on the sphere, from the ``refine_starts`` best
    directions, on a log-sum-exp-smoothed ``h`` with decaying temperature and step length.
    Every evaluated ``h(u)`` is an upper bound on the true value, so the result is an upper
    bound (measured error: ``docs/metrics.md``).

    Args:
        points: ``[C, 3]`` contact points (in).
        normals: ``[C, 3]`` inward unit normals.
        center: ``[3]`` torque reference (object centre, in).
        model: static contact model (friction, torsion, torque scale).
        directions: ``[M, 6]`` unit directions; default ``wrench_directions()`` (M = 512).
        mask: ``[C]`` bool, active contacts (default all).
        polyhedral: use the inscribed ``num_cone_edges`` cone instead of the circular one.
        refine_starts, refine_steps: static refinement sizes (0 steps disables it).
        empty_value: returned when no contact is active.
    """
    if directions is None:
        directions = wrench_directions()
    directions = jnp.asarray(directions, jnp.float32)
    maps = _contact_maps(points, normals, center, model)  # [C, 6, k]
    C = maps.shape[0]
    active = jnp.ones(C, bool) if mask is None else jnp.asarray(mask, bool)

    # Candidates from the least left-singular vector of the scaled, masked grasp matrix.
    Gs = grasp_matrix(points, normals, center, model, active=active, scaled=True)
    # only a start direction for the minimum over directions (whose value's gradient does not
    # depend on how the minimiser was found): no gradient through the eigen-solver
    _, v0 = smallest_eigenpair(jax.lax.stop_gradient(Gs @ Gs.T))
    cand = jnp.concatenate([directions, v0[None], -v0[None]], axis=0)

    def h_of(u):  # exact support function, [..., 6] -> [...]
        return jnp.max(_support_values(u, maps, model, active, polyhedral), axis=(-2, -1))

    h_all = h_of(cand)
    best = jnp.min(h_all)
    if refine_steps > 0 and refine_starts > 0:
        K = min(int(refine_starts), cand.shape[0])
        _, idx = jax.lax.top_k(-h_all, K)
        u0 = cand[idx]
        T = int(refine_steps)
        # Geometric schedules: step length on the sphere (rad) and smoothing temperature.
        steps = 0.5 * (0.02 ** (np.arange(T) / max(T - 1, 1)))
        temps = 0.1 * (0.02 ** (np.arange(T) / max(T - 1, 1)))

        def smooth_h(u, tau):
            s = _support_values(u, maps, model, active, polyhedral, eps2=(0.1 * tau) ** 2)
            return tau * jax.nn.logsumexp(s / tau)

        sgrad = jax.vmap(jax.grad(smooth_h), in_axes=(0, None))

        def body(i, carry):
            u, lo = carry
            w = sgrad(u, jnp.asarray(temps)[i])
            g = w - jnp.sum(w * u, -1, keepdims=True) * u
            gn = jnp.sqrt(jnp.sum(g * g, -1, keepdims=True) + _TINY)
            u = _normalize(u - jnp.asarray(steps)[i] * g / gn)
            hn = h_of(u)
            return u, jnp.minimum(lo, jnp.min(hn))

        _, best = jax.lax.fori_loop(0, T, body, (u0, best))
    return jnp.where(jnp.any(active), best, jnp.float32(empty_value))


def force_closure(
    points: Array,
    normals: Array,
    center: Array,
    model: ContactModel = DEFAULT_MODEL,
    directions: Array | None = None,
    mask: Array | None = None,
    tol: float = 1e-3,
    rank_tol: float = 1e-4,
    q1: Array | None = None,
) -> Array:
    """Force closure (``[] bool``): signed Q1 > ``tol`` and the friction-scaled grasp matrix
    has rank 6 (least singular value > ``rank_tol``).  Q1 is an upper bound, so ``tol`` should
    exceed its error (``docs/metrics.md``).  ``q1``: the :func:`epsilon_quality` of these
    contacts when already computed (``directions`` then unused)."""
    q = epsilon_quality(points, normals, center, model, directions, mask) if q1 is None else q1
    active = None if mask is None else jnp.asarray(mask, bool)
    G = grasp_matrix(points, normals, center, model, active=active, scaled=True)
    return (q > tol) & (min_singular_value(G) > rank_tol)


def epsilon_term(
    points: Array,
    normals: Array,
    active: Array,
    center: Array,
    model: ContactModel = DEFAULT_MODEL,
    directions: Array | None = None,
) -> Array:
    """Fitness term: signed Q1 (``[] float32``, larger is better) over the active contacts.

    ``points, normals [C, 3]``, ``active [C] bool``, ``center [3]``; see
    :func:`epsilon_quality`.  ``EMPTY_Q1`` (-2) when no contact is active."""
    return epsilon_quality(points, normals, center, model, directions, active)


def grasp_isotropy_term(
    points: Array,
    normals: Array,
    active: Array,
    center: Array,
    model: ContactModel = DEFAULT_MODEL,
) -> Array:
    """Fitness term: least singular value of the (unscaled) grasp matrix over the active
    contacts (``[] float32``, larger is better; 0 when the contacts cannot span all wrenches).
    ``points, normals [C, 3]``, ``active [C] bool``, ``center [3]``."""
    return min_singular_value(grasp_matrix(points, normals, center, model, active=active))


# ----------------------------------------------------------------------------- fitness terms
# Adapters from a grasp context (jaxgrasp.fitness.GraspContext: .hand, .kin, .obj) to the
# metrics above, the terms "epsilon" and "grasp_isotropy" of jaxgrasp.terms.  The contact
# model is DEFAULT_MODEL with the object's torque scale (a box: its half-diagonal) and the
# reference point at the object's centre; a fingertip is a contact when it touches the
# object (signed distance of its centre below the fingertip radius).
FITNESS_NUM_DIRECTIONS = 256
FITNESS_REFINE_STARTS = 4
FITNESS_REFINE_STEPS = 16


def grasp_contacts(ctx):
    """``(points [F,3], inward normals [F,3], active [F], model)`` of a grasp context: the
    object's :meth:`~jaxgrasp.objects.Box.fingertip_contacts` and the contact model with the
    object's torque scale."""
    obj = ctx.obj
    points, normals, active = obj.fingertip_contacts(
        ctx.kin.fingertips, ctx.hand.fingertip_radius, touch_tolerance=0.0)
    model = DEFAULT_MODEL._replace(torque_scale=obj.torque_scale())
    return points, normals, active, model


def epsilon_from_context(ctx) -> Array:
    """Signed Ferrari-Canny Q1 of the fingertip contacts (the ``epsilon`` fitness term).

    Uses ``FITNESS_NUM_DIRECTIONS`` sampled wrench directions and a short refinement
    (``FITNESS_REFINE_STARTS`` x ``FITNESS_REFINE_STEPS``), cheaper than the defaults of
    :func:`epsilon_quality`; the error bound of this setting is in docs/metrics.md."""
    points, normals, active, model = grasp_contacts(ctx)
    return epsilon_quality(points, normals, ctx.obj.center, model,
                           wrench_directions(FITNESS_NUM_DIRECTIONS), active,
                           refine_starts=FITNESS_REFINE_STARTS,
                           refine_steps=FITNESS_REFINE_STEPS)


def isotropy_from_context(ctx) -> Array:
    """Least singular value of the fingertip grasp matrix (the ``grasp_isotropy`` term)."""
    points, normals, active, model = grasp_contacts(ctx)
    return grasp_isotropy_term(points, normals, active, ctx.obj.center, model)


# ----------------------------------------------------------------------------- squeeze model
# A linear compliance model of the MuJoCo hold test's squeeze (jaxgrasp.physics): every
# finger is a position servo of joint stiffness kp, commanded to move its fingertip centre
# SQUEEZE_DEPTH_IN further into the object along the contact normal (damped least squares,
# as physics.squeeze_targets).  A fingertip that sticks to the object then pushes with
# f_i = K_i (d_i n_i - u_i), K_i = kp (J_i J_i^T + lambda^2 I)^-1 its Cartesian stiffness
# and u_i the motion of the contact point.  The free object settles where the fingertip
# forces balance: delta = Kg^-1 b with Kg = sum_i G_i K_i G_i^T, b = sum_i G_i K_i d_i n_i
# (G_i = [I; [r_i]x], r_i = contact point - object centre).  Its rotational part |delta_r|
# is the predicted rotation the squeeze alone gives the object: the hold test fails at 15
# degrees.  Fingers whose predicted normal force is negative lift off (active set, a fixed
# number of re-solves); a pushing fingertip also resists turning about its normal
# (soft-finger torsion, lever SQUEEZE_TORSION_LEVER_IN).  kp cancels (delta is homogeneous of
# degree 0 in K), so only the geometry, the depths, the damping and the lever matter.
# See docs/physics.md, "Why grasps fail".
#: The hold test's squeeze depth (``physics.ValidationConfig.squeeze_depth``), in.
SQUEEZE_DEPTH_IN = 0.2
#: The damping of ``physics.squeeze_targets`` (1e-3 m) in inches.
SQUEEZE_DAMPING_IN = 1e-3 * INCHES_PER_METRE
#: Torsion lever (in) of the soft-finger torsional stiffness (see ``squeeze_response``).
SQUEEZE_TORSION_LEVER_IN = 0.1
#: Active-set re-solves (fingers with a negative normal force are dropped).
SQUEEZE_ITERATIONS = 3
#: The predicted rotation is clipped to this (rad): the linear model means nothing beyond.
SQUEEZE_MAX_ROTATION = 1.0


def _cross_matrix(r: Array) -> Array:
    """``[..., 3] -> [..., 3, 3]``: ``[r]x`` with ``[r]x v = r x v``."""
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1),
                      jnp.stack([-y, x, o], -1)], -2)


def _inv3_spd(a: Array) -> Array:
    """Inverse of symmetric positive-definite ``[..., 3, 3]`` matrices (adjugate / det)."""
    c = jnp.stack([jnp.cross(a[..., 1, :], a[..., 2, :]),
                   jnp.cross(a[..., 2, :], a[..., 0, :]),
                   jnp.cross(a[..., 0, :], a[..., 1, :])], axis=-1)
    det = jnp.sum(a[..., 0, :] * c[..., :, 0], axis=-1)
    return c / jnp.maximum(det, _TINY)[..., None, None]


def _solve_spd(a: Array, b: Array) -> Array:
    """``a^-1 b`` for a symmetric positive-definite ``[n, n]`` matrix (small, static ``n``)
    by an unrolled Cholesky factorisation: plain arithmetic, no LAPACK custom call (see
    :func:`smallest_eigenpair`); pivots are clamped positive, so the result is always
    finite."""
    n = a.shape[-1]
    L = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = a[..., i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            if i == j:
                L[i][i] = jnp.sqrt(jnp.maximum(s, _TINY))
            else:
                L[i][j] = s / L[j][j]
    y = [None] * n
    for i in range(n):
        s = b[..., i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y[i] = s / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s / L[i][i]
    return jnp.stack(x, axis=-1)


def fingertip_jacobians(fingertips: Array, joint_positions: Array, joint_axes: Array) -> Array:
    """Positional Jacobians of revolute chains: ``[F, 3] , [F, J, 3], [F, J, 3] -> [F, 3, J]``.

    Column ``j`` of finger ``f`` is ``a_fj x (tip_f - p_fj)`` (unit world joint axis
    ``a_fj``, joint position ``p_fj``); inches per radian."""
    lever = fingertips[:, None, :] - joint_positions
    return jnp.swapaxes(jnp.cross(_normalize(joint_axes), lever), -1, -2)


def squeeze_response(points: Array, normals: Array, depths: Array, jacobians: Array,
                     center: Array, active: Array | None = None,
                     damping: float = SQUEEZE_DAMPING_IN,
                     torsion_lever: float = SQUEEZE_TORSION_LEVER_IN,
                     iterations: int = SQUEEZE_ITERATIONS):
    """Object motion under the hold test's squeeze, linear compliance model (see above).

    Args:
        points: ``[F, 3]`` contact points (in). normals: ``[F, 3]`` unit normals INTO the
            object. depths: ``[F]`` commanded fingertip travel into the object (in; the
            squeeze depth plus any planned penetration). jacobians: ``[F, 3, J]`` fingertip
            Jacobians (in/rad). center: ``[3]`` object centre (in). active: ``[F]`` bool,
            fingers in contact (default all).
        damping: ``lambda`` (in) of the damped least-squares stiffness.
        torsion_lever: ``rho`` (in): each pushing fingertip resists rotation about its
            normal with stiffness ``mean(diag K_i) rho^2`` (soft-finger torsion; it makes the
            rotation about a two-finger pinch axis determined).
        iterations: active-set re-solves.

    Returns:
        ``(rotation [], translation [], forces [F, 3], active [F])``: the predicted rotation
        angle (rad, small-angle ``|delta_r|``, clipped to ``SQUEEZE_MAX_ROTATION``), the
        centre's translation (in), the fingertip forces (units of kp * in, arbitrary scale)
        and the fingers still pushing.  Finite for any input (no finger active: 0, 0).
    """
    points = jnp.asarray(points, jnp.float32)
    normals = jnp.asarray(normals, jnp.float32)
    depths = jnp.asarray(depths, jnp.float32)
    jac = jnp.asarray(jacobians, jnp.float32)
    F = points.shape[0]
    act = jnp.ones((F,), bool) if active is None else jnp.asarray(active, bool)
    jjt = jac @ jnp.swapaxes(jac, -1, -2) + (damping ** 2) * jnp.eye(3, dtype=jnp.float32)
    K = _inv3_spd(jjt)                                                  # [F, 3, 3]
    r = points - jnp.asarray(center, jnp.float32)
    G = jnp.concatenate([jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (F, 3, 3)),
                         _cross_matrix(r)], axis=-2)                   # [F, 6, 3]
    GK = G @ K                                                          # [F, 6, 3]
    kg_i = GK @ jnp.swapaxes(G, -1, -2)                                 # [F, 6, 6]
    # soft-finger torsion: a sticking fingertip also resists turning about its normal,
    # stiffness (mean translational stiffness) * torsion_lever^2 about n_i
    k_mean = jnp.trace(K, axis1=-2, axis2=-1) / 3.0                     # [F]
    nn = normals[:, :, None] * normals[:, None, :]                      # [F, 3, 3]
    tors = (k_mean * torsion_lever ** 2)[:, None, None] * nn
    kg_i = kg_i.at[:, 3:, 3:].add(tors)
    cmd = depths[:, None] * normals                                     # [F, 3]
    b_i = jnp.einsum("fij,fj->fi", GK, cmd)                             # [F, 6]
    # scale-free regulariser: a tiny multiple of the stiffness' trace
    eps = 1e-6 * jnp.sum(jnp.trace(kg_i, axis1=-2, axis2=-1)) / 6.0 + _TINY
    eye6 = jnp.eye(6, dtype=jnp.float32)

    def solve(act):
        w = act.astype(jnp.float32)
        kg = jnp.einsum("f,fij->ij", w, kg_i) + eps * eye6
        b = jnp.einsum("f,fi->i", w, b_i)
        delta = _solve_spd(kg, b)
        u = jnp.einsum("fji,j->fi", G, delta)                           # contact motion
        f = w[:, None] * jnp.einsum("fij,fj->fi", K, cmd - u)
        return delta, f

    for _ in range(iterations):
        delta, f = solve(act)
        act = act & (jnp.sum(f * normals, axis=-1) > 0.0)
    delta, f = solve(act)
    ok = jnp.all(jnp.isfinite(delta)) & jnp.any(act)
    delta = jnp.where(ok, delta, 0.0)
    rot = jnp.sqrt(jnp.sum(delta[3:] ** 2))
    rot = jnp.where(ok, jnp.minimum(rot, SQUEEZE_MAX_ROTATION), 0.0)
    trans = jnp.sqrt(jnp.sum(delta[:3] ** 2))
    return rot, trans, jnp.where(ok, f, 0.0), act


def squeeze_from_context(ctx):
    """``squeeze_response`` of a grasp context: the fingertip contacts of
    :func:`grasp_contacts` (touching fingertips), commanded depth ``SQUEEZE_DEPTH_IN`` plus
    each fingertip's planned penetration, the chain Jacobians from ``ctx.kin``."""
    points, normals, active, _ = grasp_contacts(ctx)
    kin, hand = ctx.kin, ctx.hand
    axes = jnp.einsum("fjab,fjb->fja", kin.link_rotations,
                      jnp.asarray(hand.joint_axes, jnp.float32))
    jac = fingertip_jacobians(kin.fingertips, kin.joint_positions, axes)
    dist = jnp.sqrt(jnp.sum((kin.fingertips - points) ** 2, axis=-1))
    inside = jnp.sum((kin.fingertips - points) * normals, axis=-1) > 0.0  # centre past surface
    pen = jnp.where(inside, hand.fingertip_radius + dist, hand.fingertip_radius - dist)
    depths = SQUEEZE_DEPTH_IN + jnp.maximum(pen, 0.0)
    return squeeze_response(points, normals, depths, jac, ctx.obj.center, active)


def squeeze_rotation_from_context(ctx) -> Array:
    """Predicted rotation (rad, ``[]``) of the object under the hold test's squeeze (the
    ``squeeze_rotation`` fitness term; minimise)."""
    return squeeze_from_context(ctx)[0]


# ----------------------------------------------------------------------------- face margin
#: Margins beyond this (in) earn nothing more in the ``face_margin`` term.
FACE_MARGIN_CAP = 0.2


def face_margin_from_context(ctx) -> Array:
    """Sum over touching fingertips (:func:`grasp_contacts`) of ``min(margin, cap)``, in
    (the ``face_margin`` fitness term; maximise; at most ``F * FACE_MARGIN_CAP``)."""
    _, _, active, _ = grasp_contacts(ctx)
    m = ctx.obj.contact_margin(ctx.kin.fingertips)
    return jnp.sum(jnp.where(active, jnp.minimum(m, FACE_MARGIN_CAP), 0.0))
