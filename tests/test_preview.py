"""The HTML preview (jaxgrasp.preview): hand meshes, the page, and the page in a real browser."""

import shutil
import subprocess
import sys
import tempfile
from html.parser import HTMLParser

import numpy as np
import pytest
from matplotlib.colors import rgb_to_hsv, to_rgb

from jaxgrasp import Box, GraspProblem, forward_kinematics, salisbury_hand
from jaxgrasp.hands import fingertip_radii, link_radii
from jaxgrasp.preview import (
    HAND_COLOR,
    OBJECT_COLOR,
    build_figure,
    hand_meshes,
    object_mesh,
    palm_polygon,
    preview_candidates,
    write_preview,
)

HAND = salisbury_hand()
F, J = HAND.num_fingers, HAND.num_joints
BOX = Box(size=(1.0, 1.0, 4.0), position=(0.0, 0.0, 3.5))
CHROMIUM = "/usr/bin/chromium"
_BROWSER_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]


def _random_q(seed, n=None):
    lo, hi = np.asarray(HAND.lower, float), np.asarray(HAND.upper, float)
    shape = lo.shape if n is None else (n,) + lo.shape
    return lo + (hi - lo) * np.random.default_rng(seed).random(shape)


def _edges(tris):
    """Directed edges ``[3T, 2]`` of triangles ``[T, 3]``."""
    return np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])


def _signed_volume(verts, tris):
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    return float(np.einsum("ti,ti->t", a, np.cross(b, c)).sum() / 6.0)


@pytest.fixture(scope="module")
def meshes():
    q = _random_q(0)
    return q, hand_meshes(HAND, q)


def test_hand_meshes_shapes_and_indices(meshes):
    _, parts = meshes
    assert len(parts) == F * J + F + 1  # links, fingertips, palm
    for verts, tris in parts:
        assert verts.dtype == np.float64 and verts.ndim == 2 and verts.shape[1] == 3
        assert np.issubdtype(tris.dtype, np.integer) and tris.ndim == 2 and tris.shape[1] == 3
        assert len(tris) > 0 and tris.min() >= 0 and tris.max() < len(verts)
        assert np.all(np.isfinite(verts))
    sizes = sum(len(v) for v, _ in parts), sum(len(t) for _, t in parts)
    assert sizes[0] < 1500 and sizes[1] < 3000  # coarse: 32 candidates stay a small page


def test_capsules_and_spheres_are_closed_and_outward(meshes):
    _, parts = meshes
    for verts, tris in parts[:F * J + F]:
        directed = _edges(tris)
        # every directed edge once, and its reverse once: a closed, consistently oriented surface
        assert len({tuple(e) for e in directed}) == len(directed)
        assert {tuple(e) for e in directed} == {tuple(e) for e in directed[:, ::-1]}
        assert _signed_volume(verts, tris) > 0.0  # counter-clockwise from outside


def test_meshes_sit_on_the_kinematics(meshes):
    q, parts = meshes
    kin = forward_kinematics(HAND, q.astype(np.float32))
    tips = np.asarray(kin.fingertips, np.float64)
    a = np.asarray(kin.segment_starts, np.float64).reshape(-1, 3)
    b = np.asarray(kin.segment_ends, np.float64).reshape(-1, 3)
    link_r = np.asarray(link_radii(HAND), np.float64).reshape(-1)
    tip_r = np.asarray(fingertip_radii(HAND), np.float64)
    for f in range(F):
        verts, _ = parts[F * J + f]
        np.testing.assert_allclose(verts.mean(axis=0), tips[f], atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(verts - tips[f], axis=-1), tip_r[f], atol=1e-6)
    for k in range(F * J):  # every capsule vertex is one link radius from its segment
        verts, _ = parts[k]
        d = b[k] - a[k]
        t = np.clip((verts - a[k]) @ d / max(d @ d, 1e-30), 0.0, 1.0)
        dist = np.linalg.norm(verts - (a[k] + t[:, None] * d), axis=-1)
        np.testing.assert_allclose(dist, link_r[k], atol=1e-6)


def test_palm_is_a_disc_hull_around_the_bases_and_clipped_to_a_bounded_palm(meshes):
    _, parts = meshes
    palm, tris = parts[-1]
    assert np.all(palm[:, 2] == 0.0) and len(tris) == len(palm) - 2
    bases = np.asarray(HAND.base_positions, float)
    assert np.all(palm[:, :2].min(axis=0) < bases[:, :2].min(axis=0))
    assert np.all(palm[:, :2].max(axis=0) > bases[:, :2].max(axis=0))
    # a slab palm |x| <= 1, |y| <= 0.5, -1 <= z <= 0: the outline stays inside its top face
    slab = np.array([[[0, 0, 1, 0], [0, 0, -1, 1], [1, 0, 0, 1], [-1, 0, 0, 1],
                      [0, 1, 0, 0.5], [0, -1, 0, 0.5]]], float)
    clipped = palm_polygon(HAND._replace(palm_planes=slab))
    assert len(clipped) >= 4 and np.allclose(clipped[:, 2], 0.0)
    assert np.all(np.abs(clipped[:, 0]) <= 1.0 + 1e-9)
    assert np.all(np.abs(clipped[:, 1]) <= 0.5 + 1e-9)
    assert len(palm_polygon(HAND._replace(palm_planes=np.zeros((0, 1, 4))))) == 0


def test_object_mesh_fans_the_faces():
    verts, tris = object_mesh(BOX.geometry())
    assert verts.shape == (8, 3) and tris.shape == (12, 3)
    assert _signed_volume(verts, tris) == pytest.approx(4.0)


def test_missing_plotly_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "plotly", None)  # import plotly now fails
    with pytest.raises(ImportError) as err:
        write_preview(tmp_path / "p.html", BOX.geometry(), [])
    assert str(err.value) == "preview needs plotly: pip install 'jaxgrasp[preview]'"


# ----------------------------------------------------------------------------- the page
class _Verdict:
    """Stands for a ``jaxgrasp.physics.ValidationResult`` (a verdict with ``to_dict()``)."""

    def to_dict(self):
        return {"success": False, "directions": {"+x": {"passed": True}, "-z": {"passed": False}},
                "max_penetration_mm": 1.5, "max_penetration_body": "ff_medial"}


VERDICTS = [
    {"success": True, "directions": {d: {"passed": True} for d in ("+x", "-x", "+z")},
     "max_penetration_mm": 0.25},
    _Verdict(),
    None,
]


def _report(i):
    """A dict shaped like ``GraspProblem.report`` (only the keys the preview reads)."""
    return {"fitness": [-1.23456, 3.14159, 0.5][i], "feasible": i > 0,
            "components": {"sphere_area": 0.1 * i, "triangle_area": 2.0 + i, "epsilon": -0.5},
            "quality": {"epsilon": [0.0123, None, -0.2][i]}}


def _check_page(path, reports):
    """The page at ``path`` is self-contained and shows every candidate of ``reports``."""
    text = path.read_text(encoding="utf-8")
    loads = []  # what the page would fetch: src/href of script, link, img, iframe tags

    class Tags(HTMLParser):
        def handle_starttag(self, tag, attrs):
            if tag in ("script", "link", "img", "iframe"):
                loads.extend(v for k, v in attrs if k in ("src", "href") and v)

    Tags().feed(text)
    assert loads == []
    assert "plotly.js v" in text and "Plotly.newPlot" in text  # plotly's code is inside
    assert f"{len(reports)} candidates" in text and "inches" in text
    for r in reports:
        assert f"{r['fitness']:.4g}" in text
        assert all(name in text for name in r["components"])


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    pytest.importorskip("plotly")
    reports = [_report(i) for i in range(3)]
    path = preview_candidates(tmp_path_factory.mktemp("preview") / "preview.html", HAND, BOX,
                              _random_q(1, 3), reports, VERDICTS, title="test preview")
    return path, reports


def test_page_is_self_contained_and_lists_every_candidate(page):
    path, reports = page
    _check_page(path, reports)
    text = path.read_text(encoding="utf-8")
    assert "held" in text and "failed" in text and "not tested" in text
    assert "3/3" in text and "1/2 (failed -z)" in text and "1.5 mm (ff_medial)" in text
    assert "0.0123" in text  # Q1


def test_figure_has_one_equal_aspect_frame_and_one_hand_per_step(meshes):
    pytest.importorskip("plotly")
    _, parts = meshes
    cands = [{"meshes": parts, "fitness": 1.0, "feasible": True, "components": {}, "q1": None,
              "verdict": None, "label": ""}] * 2
    fig = build_figure(BOX.geometry(), cands)
    scene = fig.layout.scene
    spans = [np.ptp(getattr(scene, f"{a}axis").range) for a in "xyz"]
    ratios = [getattr(scene.aspectratio, a) for a in "xyz"]
    np.testing.assert_allclose(np.array(ratios) / np.array(spans), ratios[0] / spans[0])
    assert [t.visible for t in fig.data] == [True, True, False]
    steps = fig.layout.sliders[0].steps
    assert [s.args[0]["visible"] for s in steps] == [[True, True, False], [True, False, True]]


def test_write_preview_checks_its_input(tmp_path):
    pytest.importorskip("plotly")
    with pytest.raises(ValueError, match="at least one candidate"):
        write_preview(tmp_path / "p.html", BOX.geometry(), [])
    with pytest.raises(ValueError, match="one entry per candidate"):
        preview_candidates(tmp_path / "p.html", HAND, BOX, _random_q(2, 2), [_report(0)])
    one = dict(_report(0), components={"per_finger": [0.5, 0.25, 0.125]})
    text = preview_candidates(tmp_path / "one.html", HAND, None, _random_q(2, 1), [one],
                              ).read_text(encoding="utf-8")
    assert "1 candidate " in text and "no object" in text and "[0.5, 0.25, 0.125]" in text


@pytest.mark.slow  # GraspProblem.report compiles for about 35 s of CPU
def test_page_of_real_reports(tmp_path):
    pytest.importorskip("plotly")
    problem = GraspProblem(HAND, BOX)
    genomes = _random_q(3, 3)
    reports = [problem.report(q) for q in genomes]
    candidates = [{"meshes": hand_meshes(HAND, q), "fitness": r["fitness"],
                   "feasible": r["feasible"], "components": r["components"],
                   "q1": r["quality"]["epsilon"], "verdict": None, "label": f"#{i + 1}"}
                  for i, (q, r) in enumerate(zip(genomes, reports, strict=True))]
    path = write_preview(tmp_path / "preview.html", BOX.geometry(), candidates)
    _check_page(path, reports)
    assert path == preview_candidates(path, HAND, BOX, genomes, reports)
    _check_page(path, reports)


def _chromium(*args, timeout=60):
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run([CHROMIUM, *_BROWSER_FLAGS, f"--user-data-dir={profile}", *args],
                              capture_output=True, text=True, timeout=timeout, check=True)


@pytest.mark.skipif(shutil.which(CHROMIUM) is None,
                    reason="Chromium not installed (apt-get install chromium)")
def test_page_renders_in_headless_chromium(page, tmp_path):
    path, _ = page
    png = tmp_path / "shot.png"
    # one browser run: the page opened at candidate 3 (#3), its DOM dumped and a screenshot
    dom = _chromium(f"--screenshot={png}", "--dump-dom", "--window-size=1200,900",
                    "--virtual-time-budget=10000", path.as_uri() + "#3").stdout
    import matplotlib.image

    rgb = matplotlib.image.imread(png)[..., :3].reshape(-1, 3)
    assert len(np.unique(np.round(rgb * 255).astype(int), axis=0)) > 500  # not blank
    hsv = rgb_to_hsv(rgb)
    vivid = (hsv[:, 1] > 0.5) & (hsv[:, 2] > 0.25)
    for color in (HAND_COLOR, OBJECT_COLOR):  # shaded, so matched by hue
        hue = rgb_to_hsv(np.array(to_rgb(color)))[0]
        dh = np.abs((hsv[:, 0] - hue + 0.5) % 1.0 - 0.5)
        assert np.count_nonzero(vivid & (dh < 0.03)) > 2000, color

    assert "3 candidates" in dom
    assert 'class="gl-container"' in dom and 'class="slider-container"' in dom  # plotly drew
    assert 'id="jg-current">candidate 3 of 3 (#3): fitness 0.5' in dom  # the script selected
    assert '<tr data-index="2" class="current">' in dom
