"""Headless grasp and convergence pictures (jaxgrasp.viz)."""

import threading

import numpy as np
import pytest
from matplotlib.figure import Figure

from jaxgrasp.evolve import History
from jaxgrasp.hands import make_hand, salisbury_hand
from jaxgrasp.kinematics import forward_kinematics
from jaxgrasp.objects import Box
from jaxgrasp.viz import VIEWS, finger_names, plot_convergence, plot_grasp

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FLEXED = np.array([[0.3, 0.4, 0.8], [-0.3, 0.4, 0.8], [0.0, 0.5, 1.0]])


def _rot(axis, a):
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@pytest.fixture(scope="module")
def hand():
    return salisbury_hand()


@pytest.fixture(scope="module")
def box():
    return Box(size=(1, 1, 4), position=(0, 0, 3.5))


def _assert_png(path, min_bytes=20_000):
    assert path.exists()
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > min_bytes


def _pixels(fig):
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba()).copy()


def _texts(fig):
    out = [t.get_text() for t in fig.texts]
    for leg in fig.legends:
        out += [t.get_text() for t in leg.get_texts()]
    return out


def test_salisbury_grasps_png_and_differ(hand, box, tmp_path):
    p0, p1 = tmp_path / "zeros.png", tmp_path / "sub" / "flexed.png"
    f0 = plot_grasp(hand, np.zeros((3, 3)), box, 0.5, title="zeros", path=p0)
    f1 = plot_grasp(hand, FLEXED, box, 0.5, path=p1)
    assert isinstance(f0, Figure) and isinstance(f1, Figure)
    _assert_png(p0)
    _assert_png(p1)
    a0, a1 = _pixels(f0), _pixels(f1)
    assert a0.shape == a1.shape
    assert a0.shape[:2] == (round(5.5 * 110), round(15 * 110))
    assert np.mean(np.any(a0 != a1, axis=-1)) > 0.005  # the pictures differ visibly
    assert f0._suptitle is not None and f0._suptitle.get_text() == "zeros"


def test_three_labelled_views_equal_aspect(hand, box):
    q = FLEXED
    fig = plot_grasp(hand, q, box, 0.5)
    axes = fig.axes
    assert len(axes) == 3
    kin = forward_kinematics(hand, q)
    tips = np.asarray(kin.fingertips)
    half = np.asarray(box.size) / 2
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                        for sz in (-1, 1)]) * half + np.asarray(box.position)
    for ax, (name, elev, azim, _) in zip(axes, VIEWS, strict=True):
        assert name in ax.get_title()
        assert ax.elev == pytest.approx(elev) and ax.azim == pytest.approx(azim)
        lims = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
        spans = lims[:, 1] - lims[:, 0]
        np.testing.assert_allclose(spans, spans[0], rtol=1e-6)
        np.testing.assert_allclose(ax.get_box_aspect() / ax.get_box_aspect()[0], 1, rtol=1e-6)
        for pts in (tips, corners, np.asarray(kin.joint_positions).reshape(-1, 3)):
            assert np.all(pts >= lims[:, 0]) and np.all(pts <= lims[:, 1])
    names = [a.get_title() for a in axes]
    assert names == ["Asymmetric view", "Side view", "Top view"]
    labels = _texts(fig)
    for n in ("finger 1", "finger 2", "thumb"):
        assert n in labels


def test_rotated_box_with_components(hand, tmp_path):
    rot = _rot("z", 0.5) @ _rot("y", np.pi / 2)
    box = Box(size=(1, 1, 4), position=(0, 0, 3.0), rotation=rot)
    comps = {"sphere_area": 1.25, "triangle_area": np.float32(2.5), "contact_planes": 3}
    path = tmp_path / "rot.png"
    fig = plot_grasp(hand, FLEXED, box, 0.5, components=comps, feasible=False, path=path)
    _assert_png(path)
    text = "\n".join(_texts(fig))
    assert "sphere_area: 1.25" in text and "triangle_area: 2.5" in text
    assert "feasible: NO" in text
    # the rotated box is drawn differently from the upright one
    upright = plot_grasp(hand, FLEXED, Box(size=(1, 1, 4), position=(0, 0, 3.0)), 0.5,
                         components=comps, feasible=False)
    assert np.any(_pixels(fig) != _pixels(upright))


def test_evaluate_report_as_components(hand, box):
    # the dict layout of GraspProblem.evaluate (built here, so no fitness compile is needed)
    q = np.zeros((3, 3))
    report = {"fitness": np.float32(3.5), "feasible": np.bool_(True),
              "components": {"sphere_area": np.float32(1.0), "triangle_area": np.float32(2.5)},
              "weights": {"sphere_area": 1.0, "triangle_area": 1.0},
              "rules": {"fingertip_penetration": True},
              "kinematics": forward_kinematics(hand, q)}
    fig = plot_grasp(hand, q, box, 0.5, components=report)
    text = "\n".join(_texts(fig))
    assert "fitness: 3.5" in text and "feasible: yes" in text
    for name in report["components"]:
        assert f"{name}:" in text
    assert "weights" not in text and "kinematics" not in text


def test_four_finger_two_joint_hand(tmp_path):
    f = 4  # fingers, 2 joints each
    angles = np.linspace(0, 2 * np.pi, f, endpoint=False)
    bases = np.stack([1.2 * np.cos(angles), 1.2 * np.sin(angles), np.zeros(f)], axis=-1)
    rots = [_rot("z", a + np.pi) for a in angles]  # every finger flexes towards the centre
    hand4 = make_hand(
        base_positions=bases, base_rotations=rots,
        joint_axes=[[[0, 1, 0], [0, 1, 0]]] * f,
        joint_offsets=[[[0, 0, 0], [0, 0, 2.0]]] * f,
        tip_offset=[[0, 0, 1.5]] * f,
        lower=[[-1.0, 0.0]] * f, upper=[[1.0, 2.0]] * f,
        link_radius=0.25, fingertip_radius=0.3)
    box = Box(size=(1.5, 1.5, 1.5), position=(0, 0, 3.0), rotation=_rot("x", 0.3))
    q = np.tile([[0.2, 0.6]], (f, 1))
    path = tmp_path / "four.png"
    fig = plot_grasp(hand4, q, box, sphere_radius=[0.4, 0.5, 0.6, 0.4], path=path,
                     components={"custom": 1.0})
    _assert_png(path)
    labels = _texts(fig)
    for n in finger_names(f):
        assert n in labels
    assert "thumb" not in labels
    # a flat genome and no box are accepted too
    plot_grasp(hand4, q.reshape(-1), None, 0.5)


def test_bad_q_shape(hand, box):
    with pytest.raises(ValueError):
        plot_grasp(hand, np.zeros((3, 2)), box, 0.5)


def test_finger_names():
    assert finger_names(3) == ["finger 1", "finger 2", "thumb"]
    assert finger_names(2) == ["finger 1", "finger 2"]


def test_convergence_dict_and_namedtuple(tmp_path):
    g = 50
    best = np.concatenate([[-np.inf] * 3, np.maximum.accumulate(np.linspace(0, 5, g - 3))])
    mean = np.concatenate([[np.nan] * 3, np.linspace(-1, 4, g - 3)])
    frac = np.linspace(0, 1, g)
    p1 = tmp_path / "conv_dict.png"
    f1 = plot_convergence({"best": best.tolist(), "mean": mean.tolist(),
                           "feasible_fraction": frac.tolist()}, path=p1)
    _assert_png(p1, min_bytes=10_000)
    hist = History(best=np.asarray(best, np.float32), mean=np.asarray(mean, np.float32),
                   feasible_fraction=np.asarray(frac, np.float32))
    p2 = tmp_path / "conv_nt.png"
    f2 = plot_convergence(hist, path=p2)
    _assert_png(p2, min_bytes=10_000)
    for fig in (f1, f2):
        ax, ax2 = fig.axes
        assert ax.get_xlabel() == "generation" and ax.get_ylabel() == "fitness"
        assert ax2.get_ylabel() == "feasible fraction"
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert any("best" in s for s in labels) and any("mean" in s for s in labels)
        assert any("feasible" in s for s in labels)
    # a batch of runs [B, G]
    batch = History(best=np.stack([best, best + 1]), mean=np.stack([mean, mean]),
                    feasible_fraction=np.stack([frac, frac]))
    plot_convergence(batch)
    with pytest.raises(KeyError):
        plot_convergence({"best": best, "mean": mean})
    with pytest.raises(ValueError):
        plot_convergence({"best": best, "mean": mean[:-1], "feasible_fraction": frac})


def test_no_pyplot_state_and_threads(hand, box):
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    results, errors = {}, []

    def work(i, q):
        try:
            results[i] = _pixels(plot_grasp(hand, q, box, 0.5))
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i, q))
               for i, q in enumerate([np.zeros((3, 3)), FLEXED])]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert np.any(results[0] != results[1])
    plot_convergence({"best": [1, 2], "mean": [0, 1], "feasible_fraction": [0.5, 1]})
    assert plt.get_fignums() == before


# ------------------------------------------------------------- other objects, model hands
def _stand_ins():
    """One stand-in object of each kind (tests/test_physics_models.py builds them)."""
    pytest.importorskip("trimesh")
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    import test_physics_models as M

    objs = {k: M.shape(k, (0.0, 0.0, 3.0), **d) for k, d in M.KINDS.items() if d}
    meshes = sorted(M.RANDOM_OBJ.glob("*.obj")) if M.RANDOM_OBJ.exists() else []
    if meshes:
        objs["mesh"] = M.mesh_shape(meshes[0], (0.0, 0.0, 3.0))
    return M, objs


def _nonblank(px):
    """A good share of the canvas ``px`` (RGBA) is not white."""
    assert np.mean(np.abs(px[..., :3].astype(int) - 255).sum(-1) > 40) > 0.05


def test_every_object_kind_is_drawn(hand, tmp_path):
    _, objs = _stand_ins()
    base = _pixels(plot_grasp(hand, FLEXED, None, 0.5))
    for kind, obj in objs.items():  # PNG written once; the others drawn to pixels only
        path = tmp_path / f"{kind}.png" if kind == "sphere" else None
        fig = plot_grasp(hand, FLEXED, obj, 0.5, path=path)
        if path is not None:
            _assert_png(path)
        px = _pixels(fig)
        _nonblank(px)
        assert np.mean(np.any(px != base, axis=-1)) > 0.005, kind
        assert obj.geometry().label in _texts(fig)


def test_huge_surface_is_decimated():
    from jaxgrasp.viz import _surface_polygons

    trimesh = pytest.importorskip("trimesh")
    m = trimesh.creation.icosphere(subdivisions=5)  # 20480 triangles
    polys, normals = _surface_polygons(m.vertices, m.faces.tolist(), max_faces=2000)
    assert 100 < len(polys) <= 2000 and normals.shape == (len(polys), 3)
    centres = np.array([p.mean(0) for p in polys])
    assert np.mean(np.sum(normals * centres, axis=1) > 0) > 0.95  # still facing outwards


def test_allegro_hand_is_drawn_from_its_model(tmp_path):
    M, objs = _stand_ins()
    if not M.ALLEGRO.exists():
        pytest.skip(f"needs {M.ALLEGRO}")
    from jaxgrasp.model_geoms import posed_geoms

    allegro = M.allegro_hand()
    q = M.ALLEGRO_CLOSED
    geoms = posed_geoms(allegro, q)
    assert {g.kind for g in geoms} == {"box", "capsule"}
    assert sorted({g.finger for g in geoms}) == [-1, 0, 1, 2, 3]
    # every fingertip centre lies inside its capsule's drawn surface's bounding box
    tips = np.asarray(forward_kinematics(allegro, q.astype(np.float32)).fingertips)
    caps = [g for g in geoms if g.kind == "capsule"]
    for f, tip in enumerate(tips):
        v = [g for g in caps if g.finger == f][0].vertices
        assert np.all(tip > v.min(0) - 1e-6) and np.all(tip < v.max(0) + 1e-6)
    path = tmp_path / "allegro.png"
    obj = M.shape("sphere", tips.mean(0), radius=0.8)
    fig = plot_grasp(allegro, q, obj, 0.5, path=path, title="allegro")
    _assert_png(path)
    px = _pixels(fig)
    _nonblank(px)
    other = _pixels(plot_grasp(allegro, np.zeros_like(q), obj, 0.5, title="allegro"))
    assert np.mean(np.any(px != other, axis=-1)) > 0.005
