"""An interactive preview of grasp candidates: one self-contained HTML page (plotly).

* :func:`hand_meshes` turns a hand at joint angles ``q`` into triangle meshes (NumPy): every
  link capsule, every fingertip sphere and the palm (a flat polygon around the finger
  bases, on the palm face they stand on).
* :func:`write_preview` writes the page: a rotatable 3-D scene (plotly, its JavaScript
  embedded, so the file opens offline) with the object and the hand of one candidate, a
  slider that steps through the candidates, and a table of every candidate's fitness,
  fitness components, epsilon quality (Q1) and physics verdict.
* :func:`preview_candidates` does both from a hand, an object, genomes and their reports.

Units are the library's: inches, hand frame.  plotly is optional (the ``preview`` extra);
it is imported only by :func:`write_preview`.
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from jaxgrasp.geometry import convex_hull_2d

__all__ = ["hand_meshes", "object_mesh", "write_preview", "preview_candidates",
           "HAND_COLOR", "OBJECT_COLOR"]

#: Colour of the hand (links, fingertips, palm) and of the object on the page.
HAND_COLOR = "#f07818"
OBJECT_COLOR = "#1f5fd0"

_AROUND = 10  # vertices around a capsule or sphere
_CAP_RINGS = 3  # rings of each hemisphere, pole excluded
_PALM_SIDES = 16  # vertices of each disc of the palm outline
_DIGITS = 4  # decimals of the coordinates written to the page (1e-4 in)

_MISSING_PLOTLY = "preview needs plotly: pip install 'jaxgrasp[preview]'"


# ----------------------------------------------------------------------------- meshes
def _capsule_template(around: int = _AROUND, cap_rings: int = _CAP_RINGS):
    """A unit capsule of axis ``+z``: ``(unit [V, 3], top [V], triangles [T, 3])``.

    The unit sphere is cut at its equator (the equator ring appears twice); vertices with
    ``top`` belong to the upper hemisphere, which sits at the capsule's end.  Rings are
    symmetric about the equator and evenly spaced around, so the vertex mean of a sphere
    (a capsule of zero length) is its centre.  Triangles are counter-clockwise from outside.
    """
    polar = np.pi / 2 * np.arange(1, cap_rings + 1) / cap_rings  # top rings, pole -> equator
    polar = np.concatenate([polar, np.pi - polar[::-1]])  # then the bottom hemisphere
    az = 2.0 * np.pi * np.arange(around) / around
    rings = np.stack([np.sin(polar)[:, None] * np.cos(az), np.sin(polar)[:, None] * np.sin(az),
                      np.broadcast_to(np.cos(polar)[:, None], (polar.size, around))], -1)
    unit = np.concatenate([[[0.0, 0.0, 1.0]], rings.reshape(-1, 3), [[0.0, 0.0, -1.0]]])
    n_ring = polar.size
    top = np.zeros(unit.shape[0], bool)
    top[: 1 + cap_rings * around] = True

    a = np.arange(around)
    b = (a + 1) % around
    north = np.stack([np.zeros(around, int), 1 + a, 1 + b], -1)
    r0 = 1 + np.arange(n_ring - 1)[:, None] * around  # first vertex of each ring but the last
    quads_a = np.stack([r0 + a, r0 + around + a, r0 + around + b], -1)
    quads_b = np.stack([r0 + a, r0 + around + b, r0 + b], -1)
    last = 1 + (n_ring - 1) * around
    south = np.stack([np.full(around, unit.shape[0] - 1), last + b, last + a], -1)
    tris = np.concatenate([north, quads_a.reshape(-1, 3), quads_b.reshape(-1, 3), south])
    return unit, top, tris


def _frames(axis):
    """``[N, 3, 3]`` rotations whose third column is the unit ``axis [N, 3]`` (``+z`` where
    the axis is zero)."""
    norm = np.linalg.norm(axis, axis=-1, keepdims=True)
    d = np.where(norm > 1e-12, axis / np.maximum(norm, 1e-300), [0.0, 0.0, 1.0])
    helper = np.where(np.abs(d[:, :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return np.stack([e1, np.cross(d, e1), d], axis=-1)


def capsule_meshes(starts, ends, radii):
    """Triangle meshes of capsules (a sphere where start equals end).

    Args:
        starts, ends: ``[N, 3]`` capsule axis ends, in.
        radii: ``[N]`` capsule radii, in.

    Returns:
        ``vertices [N, V, 3]`` (in, float64) and ``triangles [T, 3]`` (shared by all).
    """
    starts = np.asarray(starts, np.float64).reshape(-1, 3)
    ends = np.asarray(ends, np.float64).reshape(-1, 3)
    radii = np.asarray(radii, np.float64).reshape(-1)
    unit, top, tris = _capsule_template()
    frames = _frames(ends - starts)
    verts = (starts[:, None] + radii[:, None, None] * np.einsum("nij,vj->nvi", frames, unit)
             + top[None, :, None] * (ends - starts)[:, None])
    return verts, tris



def _clip(polygon, normal, offset):
    """The part of a convex polygon ``[H, 3]`` with ``normal . x <= offset``."""
    out = []
    gaps = polygon @ normal - offset
    for k in range(len(polygon)):
        nxt = (k + 1) % len(polygon)
        p, q, gp, gq = polygon[k], polygon[nxt], gaps[k], gaps[nxt]
        if gp <= 0.0:
            out.append(p)
        if (gp < 0.0) != (gq < 0.0) and gp != gq:
            out.append(p + (q - p) * (gp / (gp - gq)))
    return np.array(out).reshape(-1, 3)


def palm_polygon(hand, margin=None):
    """``[H, 3]`` the palm as drawn: the hull of discs of radius ``margin`` (in) around the
    finger bases, projected onto the face of the palm solid nearest to the bases and clipped
    to the solid's other faces; counter-clockwise seen from the fingers.  Empty ``[0, 3]``
    for a hand without a palm.  ``margin`` defaults to that of :func:`jaxgrasp.viz.plot_grasp`.
    """
    from jaxgrasp.hands import fingertip_radii, link_radii

    planes = np.asarray(hand.palm_planes, np.float64).reshape(-1, np.shape(hand.palm_planes)[-2], 4)
    bases = np.asarray(hand.base_positions, np.float64).reshape(-1, 3)
    real = np.any(planes[..., :3] != 0.0, axis=-1)  # [P, K]
    if planes.shape[0] == 0 or not real.any():
        return np.zeros((0, 3))
    if margin is None:
        margin = max(1.5 * float(np.max(link_radii(hand))),
                     0.6 * float(np.max(fingertip_radii(hand))), 0.25)
    gaps = np.abs(np.einsum("pkc,nc->pkn", planes[..., :3], bases) - planes[..., 3:])
    gaps = np.where(real[..., None], gaps, np.inf).mean(axis=-1)  # [P, K]
    p, k = np.unravel_index(np.argmin(gaps), gaps.shape)
    normal, offset = planes[p, k, :3], planes[p, k, 3]
    e1, e2, _ = _frames(normal[None])[0].T
    origin = normal * offset
    t = 2.0 * np.pi * np.arange(_PALM_SIDES) / _PALM_SIDES
    disc = margin * np.stack([np.cos(t), np.sin(t)], -1)
    xy = np.stack([(bases - origin) @ e1, (bases - origin) @ e2], -1)
    hull = convex_hull_2d((xy[:, None] + disc).reshape(-1, 2))
    poly = origin + hull[:, :1] * e1 + hull[:, 1:] * e2
    for kk in np.flatnonzero(real[p]):
        if kk != k:
            poly = _clip(poly, planes[p, kk, :3], planes[p, kk, 3])
    return poly


def fan_triangles(polygons):
    """``[T, 3]`` fan triangulation of polygons given as vertex-index lists."""
    tris = [(poly[0], poly[i], poly[i + 1]) for poly in polygons for i in range(1, len(poly) - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def hand_meshes(hand, q):
    """Triangle meshes of ``hand`` at joint angles ``q``, from forward kinematics.

    Args:
        hand: a :class:`~jaxgrasp.hands.Hand` of ``F`` fingers with ``J`` joints.
        q: ``[F, J]`` joint angles, rad (a flat ``[F * J]`` genome is reshaped).

    Returns:
        A list of ``(vertices [V, 3] float64 in, triangles [T, 3] int)``: the ``F * J`` link
        capsules (finger-major; a zero-length link is a sphere of the link radius), then
        the ``F`` fingertip spheres, then the palm polygon (fan-triangulated) if the hand
        has a palm.  Capsules and spheres are closed surfaces.
    """
    import jax.numpy as jnp

    from jaxgrasp.hands import fingertip_radii, link_radii
    from jaxgrasp.kinematics import forward_kinematics

    shape = (int(hand.num_fingers), int(hand.num_joints))
    q = np.asarray(q, np.float64)
    if q.size != shape[0] * shape[1]:
        raise ValueError(f"q must have shape [{shape[0]}, {shape[1]}], got {q.shape}")
    dtype = jnp.asarray(hand.base_positions).dtype
    kin = forward_kinematics(hand, jnp.asarray(q.reshape(shape), dtype))
    tips = np.asarray(kin.fingertips, np.float64)
    starts = np.concatenate([np.asarray(kin.segment_starts, np.float64).reshape(-1, 3), tips])
    ends = np.concatenate([np.asarray(kin.segment_ends, np.float64).reshape(-1, 3), tips])
    radii = np.concatenate([np.asarray(link_radii(hand), np.float64).reshape(-1),
                            np.asarray(fingertip_radii(hand), np.float64).reshape(-1)])
    verts, tris = capsule_meshes(starts, ends, radii)
    meshes = [(v, tris.copy()) for v in verts]
    palm = palm_polygon(hand)
    if len(palm) >= 3:
        meshes.append((palm, fan_triangles([list(range(len(palm)))])))
    return meshes


def object_mesh(geometry):
    """``(vertices [V, 3] float64 in, triangles [T, 3] int)`` of an
    :class:`~jaxgrasp.objects.ObjectGeometry` (its polygon faces fan-triangulated)."""
    return np.asarray(geometry.vertices, np.float64).reshape(-1, 3), fan_triangles(geometry.faces)


def merge_meshes(meshes):
    """One ``(vertices [V, 3], triangles [T, 3])`` of a list of meshes."""
    if not meshes:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    offsets = np.cumsum([0] + [len(v) for v, _ in meshes[:-1]])
    verts = np.concatenate([np.asarray(v, np.float64).reshape(-1, 3) for v, _ in meshes])
    tris = np.concatenate([np.asarray(t, np.int64).reshape(-1, 3) + o
                           for (_, t), o in zip(meshes, offsets, strict=True)])
    return verts, tris


# ----------------------------------------------------------------------------- text
def _fmt(value, digits: int = 4) -> str:
    """A value for the page: ``–`` for None, yes/no, a number to ``digits`` digits, or a
    list of them."""
    if value is None:
        return "–"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    arr = np.asarray(value, np.float64)
    if arr.size != 1:
        return "[" + ", ".join(_fmt(v, digits) for v in arr.reshape(-1)) + "]"
    value = float(arr.reshape(()))
    return f"{value:.{digits}g}" if np.isfinite(value) else str(value)


def _verdict_dict(verdict):
    """A physics verdict as a dict (a mapping, or anything with ``to_dict()``), or None."""
    if verdict is None:
        return None
    if isinstance(verdict, Mapping):
        return dict(verdict)
    if hasattr(verdict, "to_dict"):
        return verdict.to_dict()
    raise TypeError("a verdict must be a mapping or have to_dict()")


def verdict_summary(verdict) -> dict:
    """``{"physics", "directions", "penetration"}`` display texts of a physics verdict."""
    verdict = _verdict_dict(verdict)
    if verdict is None:
        return {"physics": "not tested", "directions": "–", "penetration": "–"}
    dirs = dict(verdict.get("directions") or {})
    passed = [k for k, v in dirs.items() if bool(v.get("passed") if isinstance(v, Mapping) else v)]
    failed = [k for k in dirs if k not in passed]
    text = f"{len(passed)}/{len(dirs)}"
    if failed:
        text += " (failed " + " ".join(failed) + ")"
    pen = verdict.get("max_penetration_mm")
    where = f" ({verdict['max_penetration_body']})" if verdict.get("max_penetration_body") else ""
    return {"physics": "held" if verdict.get("success") else "failed",
            "directions": text if dirs else "–",
            "penetration": "–" if pen is None else f"{float(pen):.3g} mm{where}"}


def _candidate_lines(i: int, n: int, cand: Mapping) -> list[str]:
    """Lines describing candidate ``i`` of ``n`` (title and annotation of its slider step)."""
    v = verdict_summary(cand.get("verdict"))
    label = f" ({cand['label']})" if cand.get("label") else ""
    head = (f"candidate {i + 1} of {n}{label}: fitness "
            f"{_fmt(cand.get('fitness'))} ({'feasible' if cand.get('feasible') else 'infeasible'})"
            f", Q1 {_fmt(cand.get('q1'))}")
    phys = f"physics: {v['physics']}"
    if v["physics"] != "not tested":
        phys += f", directions passed {v['directions']}, max penetration {v['penetration']}"
    comps = [f"{k}: {_fmt(val)}" for k, val in dict(cand.get("components") or {}).items()]
    return [head, phys, *comps]


def _table(candidates) -> str:
    """The HTML table of every candidate (one row each, a column per component)."""
    names = []
    for cand in candidates:
        names += [k for k in dict(cand.get("components") or {}) if k not in names]
    head = ["#", "label", "fitness", "feasible", "Q1", "physics", "directions passed",
            "max penetration", *names]
    rows = []
    for i, cand in enumerate(candidates):
        v = verdict_summary(cand.get("verdict"))
        comps = dict(cand.get("components") or {})
        cells = [str(i + 1), cand.get("label") or "", _fmt(cand.get("fitness")),
                 _fmt(bool(cand.get("feasible"))), _fmt(cand.get("q1")), v["physics"],
                 v["directions"], v["penetration"], *(_fmt(comps.get(k)) for k in names)]
        cls = "held" if v["physics"] == "held" else "failed" if v["physics"] == "failed" else ""
        rows.append(f'<tr data-index="{i}" class="{cls}">'
                    + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    return ('<table id="jg-table"><thead><tr>' + "".join(f"<th>{html.escape(h)}</th>" for h in head)
            + "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>")


# ----------------------------------------------------------------------------- the page
_STYLE = """
body{font-family:sans-serif;margin:12px;color:#222}
h1{font-size:20px;margin:0 0 4px}
p{margin:2px 0 8px}
#jg-current{font-family:monospace;white-space:pre-wrap;background:#f4f4f4;padding:6px;
  border:1px solid #ccc;margin:6px 0}
#jg-table{border-collapse:collapse;font-size:12px}
#jg-table td,#jg-table th{border:1px solid #ccc;padding:2px 6px;text-align:right}
#jg-table tbody tr{cursor:pointer}
#jg-table tr.failed td:nth-child(6){color:#b00}
#jg-table tr.held td:nth-child(6){color:#070}
#jg-table tr.current{background:#ffe9a8}
"""

# Plotly's ``post_script`` ({plot_id} is the plot's div): once the page is parsed, the
# slider, a click on a table row, the arrow keys and the address's #N (1-based) select a
# candidate, whose table row and text it shows.
_SCRIPT = """
(function(){
 function init(){
  var gd = document.getElementById('{plot_id}');
  var texts = %s;
  var rows = document.querySelectorAll('#jg-table tbody tr');
  var current = 0;
  function mark(i){
    current = i;
    for (var r = 0; r < rows.length; r++) rows[r].classList.toggle('current', r === i);
    document.getElementById('jg-current').textContent = texts[i];
  }
  function select(i){
    if (!(i >= 0 && i < texts.length)) return;
    var steps = (gd.layout.sliders && gd.layout.sliders[0]) ? gd.layout.sliders[0].steps : null;
    if (!steps) { mark(i); return; }
    var lay = Object.assign({}, steps[i].args[1], {'sliders[0].active': i});
    Plotly.update(gd, steps[i].args[0], lay).then(function(){ mark(i); });
  }
  function fromHash(){
    var i = parseInt(location.hash.slice(1), 10) - 1;
    if (i >= 0 && i < texts.length && i !== current) select(i);
  }
  gd.on('plotly_sliderchange', function(e){ mark(e.slider.active); });
  rows.forEach(function(row, i){ row.addEventListener('click', function(){ select(i); }); });
  document.addEventListener('keydown', function(e){
    if (e.key === 'ArrowRight' || e.key === 'ArrowDown') select(current + 1);
    if (e.key === 'ArrowLeft' || e.key === 'ArrowUp') select(current - 1);
  });
  window.addEventListener('hashchange', fromHash);
  mark(0);
  fromHash();
 }
 if (document.readyState === 'loading') document.addEventListener('DOMContentLoaded', init);
 else init();
})();
"""


def _compact(verts, tris):
    """Coordinates rounded to 1e-4 in and indices in their smallest type, for a small page:
    plotly >= 6 writes arrays as binary (float32, uint16), plotly 5 as JSON text (where a
    rounded float64 is the shortest)."""
    import plotly

    v = np.round(np.asarray(verts, np.float64), _DIGITS)
    t = np.asarray(tris, np.int64)
    if int(plotly.__version__.split(".")[0]) >= 6:
        v = v.astype(np.float32)
        t = t.astype(np.uint16 if len(v) < 2 ** 16 else np.int32)
    return v, t


def _mesh3d(verts, tris, color, name, visible=True, opacity=1.0, flat=False):
    import plotly.graph_objects as go

    v, t = _compact(verts, tris)
    return go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=t[:, 0], j=t[:, 1], k=t[:, 2],
                     color=color, opacity=opacity, flatshading=flat, name=name,
                     visible=visible, hoverinfo="name", showlegend=False,
                     lighting=dict(ambient=0.55, diffuse=0.8, specular=0.1, roughness=0.9))


def _bounds(obj_geometry, candidates):
    """``([3], [3])`` the corners of the box around the object and every candidate's hand."""
    pts = [np.asarray(v, np.float64).reshape(-1, 3) for c in candidates for v, _ in c["meshes"]]
    if obj_geometry is not None:
        pts.append(np.asarray(obj_geometry.vertices, np.float64).reshape(-1, 3))
    pts = np.concatenate(pts) if pts else np.zeros((1, 3))
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    return (pts.min(axis=0), pts.max(axis=0)) if len(pts) else (np.zeros(3), np.zeros(3))


def build_figure(obj_geometry, candidates, *, title=None):
    """The plotly figure of the page (object, one hand trace per candidate, the slider)."""
    import plotly.graph_objects as go

    n = len(candidates)
    traces = []
    if obj_geometry is not None:
        traces.append(_mesh3d(*object_mesh(obj_geometry), OBJECT_COLOR,
                              getattr(obj_geometry, "label", "object"), opacity=0.75, flat=True))
    n_obj = len(traces)
    for i, cand in enumerate(candidates):
        traces.append(_mesh3d(*merge_meshes(cand["meshes"]), HAND_COLOR,
                              f"candidate {i + 1}", visible=i == 0))
    title = title or "grasp candidates"
    steps = []
    for i, cand in enumerate(candidates):
        lines = _candidate_lines(i, n, cand)
        visible = [True] * n_obj + [j == i for j in range(n)]
        note = dict(text="<br>".join(html.escape(s) for s in lines[2:]), x=0.0, y=1.0,
                    xref="paper", yref="paper", xanchor="left", yanchor="top",
                    showarrow=False, align="left", font=dict(family="monospace", size=11),
                    bgcolor="rgba(255,255,255,0.8)")
        steps.append(dict(method="update", label=str(i + 1),
                          args=[{"visible": visible},
                                {"title.text": f"{html.escape(title)}<br><sub>"
                                               + "<br>".join(html.escape(s) for s in lines[:2])
                                               + "</sub>",
                                 "annotations": [note]}]))
    fig = go.Figure(traces)
    lo, hi = _bounds(obj_geometry, candidates)
    pad = 0.03 * float(np.max(hi - lo)) + 0.05
    lo, hi = lo - pad, hi + pad
    axes = {f"{a}axis": dict(title=f"{a} (in)", range=[float(lo[k]), float(hi[k])])
            for k, a in enumerate("xyz")}
    # equal aspect in one frame for all candidates: plotly's aspectmode "data" would follow
    # the visible hand's extent (and, with fixed ranges, stretch the axes)
    span = hi - lo
    ratio = span / np.cbrt(np.prod(span))
    aspect = dict(aspectmode="manual", aspectratio=dict(zip("xyz", map(float, ratio))))
    first = steps[0]["args"][1] if steps else {"title.text": title, "annotations": []}
    fig.update_layout(
        title=dict(text=first["title.text"], x=0.5, font=dict(size=15)),
        annotations=first["annotations"],
        scene=dict(**aspect, **axes),
        sliders=[dict(active=0, steps=steps, currentvalue=dict(prefix="candidate "),
                      pad=dict(t=10))] if n > 1 else [],
        height=720, margin=dict(l=0, r=0, t=90, b=10), paper_bgcolor="white")
    return fig


def write_preview(path, obj_geometry, candidates, *, title=None):
    """Write the interactive preview page of grasp candidates (one HTML file, opens offline).

    Args:
        path: the ``.html`` file to write (parent folders are created).
        obj_geometry: the object's :class:`~jaxgrasp.objects.ObjectGeometry` (or None).
        candidates: a list of dicts, one per candidate: ``meshes`` (:func:`hand_meshes`),
            ``fitness`` (float), ``feasible`` (bool), ``components`` (``term -> value``),
            ``q1`` (epsilon quality or None), ``verdict`` (a physics verdict dict such as
            ``ValidationResult.to_dict()``, or None) and ``label`` (str).
        title: the page's heading (default ``"grasp candidates"``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        ImportError: plotly is not installed (the ``preview`` extra).
    """
    try:
        import plotly  # noqa: F401
    except ImportError:
        raise ImportError(_MISSING_PLOTLY) from None
    candidates = list(candidates)
    if not candidates:
        raise ValueError("write_preview needs at least one candidate")
    path = Path(path)
    n = len(candidates)
    fig = build_figure(obj_geometry, candidates, title=title)
    texts = ["\n".join(_candidate_lines(i, n, c)) for i, c in enumerate(candidates)]
    script = _SCRIPT % json.dumps(texts).replace("</", "<\\/")
    plot = fig.to_html(full_html=False, include_plotlyjs=True, div_id="jg-plot",
                       post_script=script, config={"displaylogo": False})
    label = getattr(obj_geometry, "label", None) or "no object"
    heading = html.escape(title or "grasp candidates")
    page = (
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">"
        f"<title>{heading}</title><style>{_STYLE}</style></head><body>"
        f"<h1>{heading}</h1>"
        f"<p id=\"jg-count\">{n} candidate{'s' if n != 1 else ''} &middot; object: "
        f"{html.escape(label)} &middot; lengths in inches (in), hand frame.</p>"
        "<p>Drag to rotate, scroll to zoom. The slider, a click on a table row or the arrow "
        "keys step through the candidates (one hand at a time); <code>#N</code> at the end of "
        "the address opens candidate N.</p>"
        f"{plot}<div id=\"jg-current\"></div><div style=\"overflow-x:auto\">{_table(candidates)}"
        "</div></body></html>\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return path


def preview_candidates(path, hand, obj, genomes, reports, verdicts=None, *, labels=None,
                       title=None):
    """:func:`write_preview` of a hand's candidate grasps of ``obj``.

    Args:
        path: the ``.html`` file to write.
        hand: the :class:`~jaxgrasp.hands.Hand`.
        obj: the object (anything with ``geometry()``), or None.
        genomes: ``[N, F * J]`` (or ``[N, F, J]``) joint angles, rad.
        reports: ``N`` dicts of :meth:`jaxgrasp.problem.GraspProblem.report`.
        verdicts: ``N`` physics verdicts (dicts or ``ValidationResult``; None entries:
            not tested), or None.
        labels: ``N`` labels (default ``"#1"``, ``"#2"``, ...).
        title: the page's heading.
    """
    genomes = list(genomes)
    if len(reports) != len(genomes) or (verdicts is not None and len(verdicts) != len(genomes)):
        raise ValueError("genomes, reports and verdicts need one entry per candidate")
    verdicts = [None] * len(genomes) if verdicts is None else list(verdicts)
    labels = [f"#{i + 1}" for i in range(len(genomes))] if labels is None else list(labels)
    candidates = [_candidate(hand, g, r, v, lab)
                  for g, r, v, lab in zip(genomes, reports, verdicts, labels, strict=True)]
    return write_preview(path, None if obj is None else obj.geometry(), candidates, title=title)


def _candidate(hand, genome, report: Mapping, verdict, label: str) -> dict:
    quality = dict(report.get("quality") or {})
    q1 = quality.get("epsilon")
    return {"meshes": hand_meshes(hand, genome), "fitness": float(report["fitness"]),
            "feasible": bool(report["feasible"]), "components": dict(report["components"]),
            "q1": None if q1 is None else float(q1), "verdict": _verdict_dict(verdict),
            "label": label}

