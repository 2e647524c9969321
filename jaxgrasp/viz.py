"""Headless pictures of grasps and of search convergence (matplotlib, Agg backend).

* :func:`plot_grasp` draws a hand in a joint configuration ``q`` together with the object
  it grasps, from the paper's three views (section 7, figure 13): *Asymmetric* (an oblique
  3-D view), *Side* (looking along the hand's ``y`` axis, so finger flexion is seen) and
  *Top* (looking down ``-z`` onto the palm).  Every view shows the palm (around the finger
  bases), the object as a translucent shaded solid (the faces of its
  :class:`~jaxgrasp.objects.ObjectGeometry`, any kind; a surface of more than 4000
  triangles is decimated for drawing), every finger's links as capsules (``link_radius``)
  in its own colour with its joints as dots (for a hand read from a model,
  ``hand.info.model_path``, the palm and links are the model's own collision geoms posed
  by MuJoCo, :func:`jaxgrasp.model_geoms.posed_geoms`; mujoco is imported only then), the
  fingertip spheres
  (``fingertip_radius``), the virtual spheres of the fitness (``sphere_radius``, wireframe)
  and the polygon through the fingertip centres (the fingertip triangle for a 3-finger
  hand).  All views use one centre and one span on every axis (equal aspect ratio), so
  distances can be compared.
* :func:`plot_convergence` draws the best and mean fitness per generation and the share of
  feasible genomes (twin axis).

Units are the library's: inches, hand frame (the views assume fingers reaching towards
``+z``, as the Salisbury hand's do).
Both functions build a :class:`matplotlib.figure.Figure` with its own
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg` and never touch ``pyplot``'s
global state, so they work without a display and from several threads.  Nothing is
closed or shown; the caller owns the returned figure.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the '3d' projection)
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from jaxgrasp.geometry import convex_hull_2d

__all__ = ["plot_grasp", "plot_convergence", "finger_names", "FINGER_COLORS", "VIEWS"]

#: One colour per finger (cycled for hands with more fingers).
FINGER_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2",
                 "#17becf", "#bcbd22")
_BOX_COLOR = "#7d8ca3"
_PALM_COLOR = "#d9c7a7"
_TRIANGLE_COLOR = "#d62728"

#: The paper's three views: (title, elevation deg, azimuth deg, hidden axis or None).
VIEWS = (
    ("Asymmetric", 25.0, -60.0, None),
    ("Side", 0.0, -90.0, "y"),  # camera on -y looking +y: x to the right, z up
    ("Top", 90.0, -90.0, "z"),  # camera on +z looking down: x to the right, y up
)

_DPI = 110
_FIGSIZE = (15.0, 5.5)


def finger_names(num_fingers: int) -> list[str]:
    """Display names: ``finger 1, finger 2, thumb`` for 3 fingers, else ``finger 1..F``."""
    if num_fingers == 3:
        return ["finger 1", "finger 2", "thumb"]
    return [f"finger {i + 1}" for i in range(num_fingers)]


# ----------------------------------------------------------------------------- geometry
def _sphere_mesh(center, radius, n_u: int = 20, n_v: int = 11):
    u = np.linspace(0.0, 2.0 * np.pi, n_u)
    v = np.linspace(0.0, np.pi, n_v)
    x = center[0] + radius * np.outer(np.cos(u), np.sin(v))
    y = center[1] + radius * np.outer(np.sin(u), np.sin(v))
    z = center[2] + radius * np.outer(np.ones_like(u), np.cos(v))
    return x, y, z


def _perpendicular_basis(d):
    """Two unit vectors perpendicular to the unit vector ``d`` and to each other."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(d, e1)


def _cylinder_mesh(a, b, radius, n_u: int = 16):
    """Surface arrays of the open cylinder of ``radius`` around the segment ``a -> b``."""
    axis = b - a
    d = axis / np.linalg.norm(axis)
    e1, e2 = _perpendicular_basis(d)
    u = np.linspace(0.0, 2.0 * np.pi, n_u)
    ring = radius * (np.cos(u)[:, None] * e1 + np.sin(u)[:, None] * e2)  # [n_u, 3]
    pts = np.stack([a + ring, b + ring], axis=1)  # [n_u, 2, 3]
    return pts[..., 0], pts[..., 1], pts[..., 2]


def _object_polygons(geometry):
    """``(vertices, polygons, outward normals)`` of an object's
    :class:`~jaxgrasp.objects.ObjectGeometry` (faces counter-clockwise seen from outside)."""
    verts = np.asarray(geometry.vertices, float)
    polys = [verts[list(idx)] for idx in geometry.faces]
    normals = []
    for poly in polys:
        n = np.cross(poly[1] - poly[0], poly[2] - poly[0])
        normals.append(n / max(np.linalg.norm(n), 1e-12))
    return verts, polys, np.array(normals)


_MAX_OBJECT_FACES = 4000  # larger surfaces are decimated (vertex clustering) for drawing


def _newell_normal(poly):
    """Unit normal of a polygon ``[K, 3]`` (Newell's method; robust to degenerate corners)."""
    c = poly.mean(axis=0)
    n = np.cross(poly - c, np.roll(poly, -1, axis=0) - c).sum(axis=0)
    return n / max(np.linalg.norm(n), 1e-12)


def _triangles(faces):
    """Polygons (index lists) as a ``[T, 3]`` triangle fan array."""
    tris = [(f[0], f[k], f[k + 1]) for f in faces for k in range(1, len(f) - 1)]
    return np.asarray(tris, dtype=int).reshape(-1, 3)


def _decimate(verts, faces, max_faces=_MAX_OBJECT_FACES):
    """``(vertices, triangles)`` of at most ``max_faces`` triangles: the surface's vertices
    merged on ever coarser grids (vertex clustering) until few enough triangles remain."""
    tris = _triangles(faces)
    if len(tris) <= max_faces:
        return verts, tris
    lo = verts.min(axis=0)
    span = max(float(np.max(verts.max(axis=0) - lo)), 1e-12)
    for cells in (128, 96, 64, 48, 32, 24, 16, 12, 8, 6, 4):
        keys = np.floor((verts - lo) / span * (cells - 1e-9)).astype(int)
        _, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        new_v = np.zeros((inv.max() + 1, 3))
        np.add.at(new_v, inv, verts)
        new_v /= np.bincount(inv)[:, None]
        t = inv[tris]
        t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])]
        t = np.unique(t, axis=0)
        if len(t) <= max_faces:
            return new_v, t
    return new_v, t


def _surface_polygons(verts, faces, max_faces=_MAX_OBJECT_FACES):
    """``(polygons, unit normals)`` of a surface (decimated above ``max_faces``)."""
    verts = np.asarray(verts, float)
    if sum(max(len(f) - 2, 1) for f in faces) > max_faces:
        verts, faces = _decimate(verts, faces, max_faces)
    polys = [verts[list(f)] for f in faces]
    return polys, np.array([_newell_normal(p) for p in polys]).reshape(-1, 3)



def _palm_polygon(base_positions, margin):
    """Rounded hull (at ``z = 0``) of discs of radius ``margin`` around the finger bases."""
    t = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    disc = margin * np.stack([np.cos(t), np.sin(t)], axis=-1)
    xy = (np.asarray(base_positions, float)[:, None, :2] + disc[None]).reshape(-1, 2)
    hull = convex_hull_2d(xy)
    return np.concatenate([hull, np.zeros((len(hull), 1))], axis=1)


def _radius_text(r):
    """``"r=0.375 in"``, or the radii joined by ``/`` when they differ."""
    r = np.asarray(r, float)
    return (f"r={r[0]:.3g} in" if np.allclose(r, r[0])
            else "r=" + "/".join(f"{v:.3g}" for v in r) + " in")


def _shade(color, normal, light=(-0.35, -0.55, 0.75), lo: float = 0.55):
    """Lambert-ish shading of ``color`` for a face with unit ``normal``."""
    light = np.asarray(light, float) / np.linalg.norm(light)
    k = lo + (1.0 - lo) * max(0.0, float(np.dot(normal, light)))
    return tuple(np.clip(np.array(to_rgb(color)) * k + 0.12 * (1.0 - k), 0.0, 1.0))


def _as_float(value):
    arr = np.asarray(value)
    return float(arr) if arr.size == 1 else arr


def _format_components(components, feasible, fitness):
    """Lines of the fitness text box."""
    lines = []
    if fitness is not None:
        lines.append(f"fitness: {float(np.asarray(fitness)):.4g}")
    if feasible is not None:
        lines.append(f"feasible: {'yes' if bool(np.asarray(feasible)) else 'NO'}")
    for name, value in (components or {}).items():
        v = _as_float(value)
        if isinstance(v, float):
            lines.append(f"{name}: {v:.4g}")
        else:
            lines.append(f"{name}: {np.array2string(v, precision=3, separator=', ')}")
    return lines


def _split_report(components):
    """Accept either ``{name: value}`` or a :meth:`GraspProblem.evaluate` report."""
    if components is None:
        return None, None, None
    if not isinstance(components, Mapping):
        raise TypeError("components must be a mapping name -> value")
    if "components" in components and isinstance(components["components"], Mapping):
        report = components
        return dict(report["components"]), report.get("feasible"), report.get("fitness")
    comps = dict(components)
    feasible = comps.pop("feasible", None)
    fitness = comps.pop("fitness", comps.pop("total", None))
    return comps, feasible, fitness


# ----------------------------------------------------------------------------- grasp plot
def plot_grasp(hand, q, box, sphere_radius=0.5, *, title=None, path=None, components=None,
               feasible=None):
    """Draw ``hand`` at joint angles ``q`` grasping ``box`` from the paper's three views.

    Args:
        hand: a :class:`~jaxgrasp.hands.Hand` with ``F`` fingers of ``J`` joints.
        q: ``[F, J]`` joint angles, rad (array-like; a flat ``[F * J]`` genome is reshaped).
        box: the object (anything with a :meth:`~jaxgrasp.objects.Box.geometry`, e.g. a
            :class:`~jaxgrasp.objects.Box`), or ``None`` to draw the hand alone.
        sphere_radius: virtual-sphere radius, in; a scalar or one per finger ``[F]``
            (``FitnessParams.sphere_radius``).
        title: figure title (optional).
        path: if given, the figure is saved there as PNG (dpi 110, 15 x 5.5 in); parent
            folders are created.
        components: optional text box: a dict ``name -> value`` of fitness components
            (keys ``'feasible'`` and ``'fitness'``/``'total'`` are shown first), or the dict
            returned by :meth:`jaxgrasp.problem.GraspProblem.evaluate`.
        feasible: optional feasibility flag for the text box (overrides one in
            ``components``).

    Returns:
        The :class:`matplotlib.figure.Figure` (with an Agg canvas; not shown, not closed).
    """
    import jax.numpy as jnp

    from jaxgrasp.kinematics import forward_kinematics

    num_f, num_j = int(hand.num_fingers), int(hand.num_joints)
    q_arr = np.asarray(q, dtype=float)
    if q_arr.size != num_f * num_j:
        raise ValueError(f"q must have shape [{num_f}, {num_j}], got {q_arr.shape}")
    q_arr = q_arr.reshape(num_f, num_j)
    dtype = jnp.asarray(hand.base_positions).dtype
    kin = forward_kinematics(hand, jnp.asarray(q_arr, dtype=dtype))
    joints = np.asarray(kin.joint_positions, float)
    tips = np.asarray(kin.fingertips, float)
    seg_a = np.asarray(kin.segment_starts, float)
    seg_b = np.asarray(kin.segment_ends, float)
    bases = np.asarray(hand.base_positions, float)
    link_r = np.broadcast_to(np.asarray(hand.link_radius, float), (num_f, num_j))
    tip_r = np.broadcast_to(np.asarray(hand.fingertip_radius, float), (num_f,))
    sph_r = np.broadcast_to(np.asarray(sphere_radius, float), (num_f,)).astype(float)

    comps, feas_in, fitness = _split_report(components)
    if feasible is None:
        feasible = feas_in

    # --- everything drawn, for the common limits
    model_geoms = _model_geoms(hand, q_arr)
    if model_geoms is None:
        palm_margin = max(1.5 * float(link_r.max()), 0.6 * float(tip_r.max()), 0.25)
        palm = _palm_polygon(bases, palm_margin)
        extent_pts = [palm, bases, joints.reshape(-1, 3)]
    else:  # the model's own collision geoms; its palm among them
        palm = None
        extent_pts = [bases, joints.reshape(-1, 3)] + [g.vertices for g in model_geoms]
    extent_pts += [tips + r for r in (sph_r[:, None], -sph_r[:, None])]
    extent_pts += [tips + tip_r[:, None], tips - tip_r[:, None]]
    box_geom = None
    if box is not None:
        geometry = box.geometry()
        if geometry.kind == "box":
            box_geom = _object_polygons(geometry)
        else:
            box_geom = (np.asarray(geometry.vertices, float).reshape(-1, 3),
                        *_surface_polygons(geometry.vertices, geometry.faces))
        extent_pts.append(box_geom[0])
    allp = np.concatenate([np.asarray(p, float).reshape(-1, 3) for p in extent_pts])
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    center = 0.5 * (lo + hi)
    half = 0.5 * float(np.max(hi - lo)) * 1.08 + 0.1

    entries = _format_components(comps, feasible, fitness)
    per_row = 5
    rows = ["    ".join(entries[i:i + per_row]) for i in range(0, len(entries), per_row)]
    top = 0.94 - (0.05 if title else 0.0) - 0.045 * len(rows)

    fig = Figure(figsize=_FIGSIZE, dpi=_DPI)
    FigureCanvasAgg(fig)
    colors = [FINGER_COLORS[i % len(FINGER_COLORS)] for i in range(num_f)]
    names = finger_names(num_f)

    for k, (view_name, elev, azim, hidden) in enumerate(VIEWS):
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        ax.set_proj_type("ortho")
        ax.view_init(elev=elev, azim=azim)
        _draw_scene(ax, palm, box_geom, joints, tips, seg_a, seg_b, link_r, tip_r, sph_r,
                    colors, model_geoms)
        ax.set_xlim(center[0] - half, center[0] + half)
        ax.set_ylim(center[1] - half, center[1] + half)
        ax.set_zlim(center[2] - half, center[2] + half)
        ax.set_box_aspect((1.0, 1.0, 1.0), zoom=1.22)
        ax.set_title(f"{view_name} view", fontsize=12, fontweight="bold", pad=2)
        for axis_name in "xyz":
            if axis_name == hidden:
                getattr(ax, f"set_{axis_name}ticks")([])
                getattr(ax, f"set_{axis_name}label")("")
            else:
                getattr(ax, f"set_{axis_name}label")(f"{axis_name} (in)", labelpad=-4)
        ax.tick_params(labelsize=7, pad=0)
        for pane in (ax.xaxis.pane, ax.yaxis.pane, ax.zaxis.pane):
            pane.set_facecolor((0.97, 0.97, 0.97, 1.0))
            pane.set_edgecolor((0.8, 0.8, 0.8, 1.0))

    handles = [Line2D([], [], color=c, lw=5, marker="o", markersize=6,
                      markerfacecolor="white", markeredgecolor="k", label=n)
               for c, n in zip(colors, names, strict=True)]
    handles.append(Line2D([], [], ls="none", marker="o", markersize=10, markerfacecolor="0.5",
                          markeredgecolor="0.5", label="fingertip (" + _radius_text(tip_r) + ")"))
    r_txt = _radius_text(sph_r)
    handles.append(Line2D([], [], ls="none", marker="o", markersize=13, markerfacecolor="none",
                          markeredgecolor="0.4", label=f"virtual sphere ({r_txt})"))
    if num_f >= 2:
        handles.append(Line2D([], [], color=_TRIANGLE_COLOR, lw=1.5, ls="--",
                              label="fingertip triangle" if num_f == 3 else "fingertip polygon"))
    if box_geom is not None:
        handles.append(Patch(facecolor=_BOX_COLOR, alpha=0.5, edgecolor="k",
                             label=geometry.label))
    handles.append(Patch(facecolor=_PALM_COLOR, alpha=0.6, edgecolor="0.4",
                         label="palm"))
    ncol = len(handles) if len(handles) <= 9 else -(-len(handles) // 2)
    bottom = 0.14 if ncol == len(handles) else 0.19
    fig.subplots_adjust(left=0.01, right=0.99, bottom=bottom, top=top, wspace=0.02)
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=9, frameon=True,
               bbox_to_anchor=(0.5, 0.005), columnspacing=1.5)

    if rows:
        color = "#fbe3e3" if feasible is not None and not bool(np.asarray(feasible)) else "white"
        fig.text(0.5, 0.925 if title else 0.985, "\n".join(rows), ha="center", va="top",
                 family="monospace", fontsize=8.5,
                 bbox=dict(boxstyle="round", facecolor=color, alpha=0.9, edgecolor="0.6"))
    if title:
        fig.suptitle(title, fontsize=13, y=0.995)
    if path is not None:
        _save(fig, path)
    return fig


def _model_geoms(hand, q):
    """The posed collision geoms of a hand read from a model (``hand.info.model_path``), or
    ``None`` for a hand built in code (drawn from its arrays; no mujoco needed)."""
    info = getattr(hand, "info", None)
    if not getattr(info, "model_path", None):
        return None
    from jaxgrasp.model_geoms import posed_geoms

    return posed_geoms(hand, q)


def _draw_model_geoms(ax, model_geoms, colors):
    """The hand model's collision geoms, shaded, in their finger's colour (palm: the palm's)."""
    polys, shades = [], []
    for g in model_geoms:
        color = _PALM_COLOR if g.finger < 0 else colors[g.finger % len(colors)]
        for face in g.faces:
            p = g.vertices[list(face)]
            polys.append(p)
            shades.append(_shade(color, _newell_normal(p)))
    if polys:
        ax.add_collection3d(Poly3DCollection(polys, facecolors=shades, edgecolors="none",
                                             linewidths=0.0, alpha=0.55))


def _draw_scene(ax, palm, box_geom, joints, tips, seg_a, seg_b, link_r, tip_r, sph_r, colors,
                model_geoms=None):
    """Everything of one view into the 3-D axes ``ax``."""
    if palm is not None:
        ax.add_collection3d(Poly3DCollection([palm], facecolors=_PALM_COLOR,
                                             edgecolors="0.45", linewidths=0.8, alpha=0.55))
    if box_geom is not None:
        _, polys, normals = box_geom
        many = len(polys) > 24  # a tessellated surface: no edges (a box keeps its edges)
        faces = Poly3DCollection(polys, facecolors=[_shade(_BOX_COLOR, n) for n in normals],
                                 edgecolors="none" if many else "0.15",
                                 linewidths=0.0 if many else 1.0, alpha=0.32)
        ax.add_collection3d(faces)
    if model_geoms is not None:
        _draw_model_geoms(ax, model_geoms, colors)
    num_f, num_j = joints.shape[:2]
    for f in range(num_f):
        c = colors[f]
        for j in range(num_j if model_geoms is None else 0):
            a, b = seg_a[f, j], seg_b[f, j]
            if np.linalg.norm(b - a) < 1e-9 or not np.all(np.isfinite([a, b])):
                continue
            ax.plot_surface(*_cylinder_mesh(a, b, link_r[f, j]), color=c, alpha=0.45, linewidth=0,
                            shade=True, antialiased=False)
        chain = np.concatenate([joints[f], tips[f][None]], axis=0)
        ax.plot(chain[:, 0], chain[:, 1], chain[:, 2], color=c, lw=3.0, solid_capstyle="round",
                zorder=5)
        ax.scatter(joints[f, :, 0], joints[f, :, 1], joints[f, :, 2], s=22, c="white",
                   edgecolors="k", linewidths=0.8, depthshade=False, zorder=6)
        ax.plot_surface(*_sphere_mesh(tips[f], tip_r[f]), color=c, alpha=0.8, linewidth=0,
                        shade=True, antialiased=False)
        ax.plot_wireframe(*_sphere_mesh(tips[f], sph_r[f], 16, 9), color=c, alpha=0.55,
                          linewidth=0.6)
    if num_f >= 2:
        loop = np.concatenate([tips, tips[:1]], axis=0) if num_f >= 3 else tips
        ax.plot(loop[:, 0], loop[:, 1], loop[:, 2], color=_TRIANGLE_COLOR, lw=1.5, ls="--",
                zorder=7)
        if num_f == 3:
            ax.add_collection3d(Poly3DCollection([tips], facecolors=_TRIANGLE_COLOR,
                                                 edgecolors="none", alpha=0.12))


def _save(fig: Figure, path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI, format="png")


# ----------------------------------------------------------------------------- convergence
def _history_field(history, name):
    if isinstance(history, Mapping):
        if name not in history:
            raise KeyError(f"history has no field {name!r}")
        value = history[name]
    elif hasattr(history, name):
        value = getattr(history, name)
    else:
        raise KeyError(f"history has no field {name!r}")
    arr = np.asarray(value, dtype=float)
    return np.where(np.isfinite(arr), arr, np.nan)


def plot_convergence(history, path=None, *, title=None):
    """Best and mean fitness per generation, and the feasible fraction (twin axis).

    Args:
        history: :class:`jaxgrasp.evolve.History` (or anything with attributes ``best``,
            ``mean``, ``feasible_fraction``) or a dict of those names to arrays/lists.  Each
            is ``[G]`` (one run) or ``[B, G]`` (a batch of runs: the mean over runs is drawn
            with a min-max band).  Non-finite values (e.g. ``-inf`` best before the first
            feasible genome, NaN mean of an all-infeasible population) are left out.
        path: if given, saved there as PNG.
        title: axes title (default ``"Convergence"``).

    Returns:
        The :class:`matplotlib.figure.Figure`.
    """
    best = _history_field(history, "best")
    mean = _history_field(history, "mean")
    frac = _history_field(history, "feasible_fraction")
    if best.ndim not in (1, 2) or mean.shape != best.shape or frac.shape != best.shape:
        raise ValueError("best, mean, feasible_fraction must share a shape [G] or [B, G]; got "
                         f"{best.shape}, {mean.shape}, {frac.shape}")
    batched = best.ndim == 2
    gens = np.arange(1, best.shape[-1] + 1)

    fig = Figure(figsize=(8.0, 4.5), dpi=_DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax2 = ax.twinx()

    def center(a):
        if not batched:
            return a
        with np.errstate(all="ignore"):
            ok = np.isfinite(a).any(axis=0)
            out = np.full(a.shape[-1], np.nan)
            out[ok] = np.nanmean(a[:, ok], axis=0)
        return out

    h_best, = ax.plot(gens, center(best), color="#1f77b4", lw=2.0, label="best fitness")
    h_mean, = ax.plot(gens, center(mean), color="#ff7f0e", lw=1.5, label="mean fitness (feasible)")
    handles = [h_best, h_mean]
    if batched:
        ok = np.isfinite(best).any(axis=0)
        lo = np.full(best.shape[-1], np.nan)
        hi = np.full(best.shape[-1], np.nan)
        lo[ok], hi[ok] = np.nanmin(best[:, ok], axis=0), np.nanmax(best[:, ok], axis=0)
        band = ax.fill_between(gens, lo, hi, color="#1f77b4", alpha=0.2,
                               label=f"best, min-max over {best.shape[0]} runs")
        handles.append(band)
    h_frac, = ax2.plot(gens, center(frac), color="#2ca02c", lw=1.2, ls="--",
                       label="feasible fraction")
    handles.append(h_frac)
    ax2.set_ylim(-0.02, 1.05)
    ax2.set_ylabel("feasible fraction", color="#2ca02c")
    ax2.tick_params(axis="y", colors="#2ca02c")
    ax.set_xlabel("generation")
    ax.set_ylabel("fitness")
    ax.set_xlim(gens[0], max(gens[-1], gens[0] + 1))
    ax.grid(True, alpha=0.35)
    ax.set_title(title or "Convergence" + (f" (mean of {best.shape[0]} runs)" if batched else ""))
    ax.legend(handles=handles, loc="lower right", fontsize=9, framealpha=0.9)
    fig.tight_layout()
    if path is not None:
        _save(fig, path)
    return fig
