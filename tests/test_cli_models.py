"""The command line with other hands and objects: bad input is one line and exit 2 with
nothing written; small runs of every object kind and of model hands write complete records."""

import json
import os

import numpy as np
import pytest

from jaxgrasp import run as cli

SHARED = os.environ.get("JAXGRASP_SHARED", "/work/shared")
ALLEGRO = os.path.join(SHARED, "hands", "allegro_right", "right_hand.xml")
RANDOM_OBJ = os.path.join(SHARED, "objects", "random", "005.obj")
LEMON = os.path.join(SHARED, "objects", "household", "lemon.obj")
TINY = ["--population", "16", "--generations", "4", "--chunk", "4", "--no-progress",
        "--no-plots", "--compile-threads", "0"]


def _fail(args, capsys, tmp_path):
    out = tmp_path / "out"
    code = cli.main([*args, *TINY, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("jaxgrasp.run: error: "), err
    assert not out.exists()
    return err[0]


@pytest.mark.parametrize("args, message", [
    (["--object", "cube"], "object must be one of"),
    (["--object", "sphere"], "needs its radius"),
    (["--object", "sphere", "--radius", "-1"], "radius must be > 0"),
    (["--object", "cylinder", "--radius", "1"], "needs its height"),
    (["--object", "ellipsoid", "--size", "1", "0", "1"], "size[1] must be > 0"),
    (["--object", "mesh"], "needs its file"),
    (["--object", "mesh", "--mesh", "no/such/file.obj"], "no/such/file.obj"),
    (["--object", "mesh", "--mesh", "x.obj", "--scale", "0"], "scale must be > 0"),
    (["--hand", "cyborg"], "hand must be one of"),
    (["--hand", "no/such/hand.xml"], "no/such/hand.xml"),
])
def test_bad_object_or_hand_is_one_line(args, message, capsys, tmp_path):
    assert message in _fail(args, capsys, tmp_path)


def test_bad_mesh_files_are_one_line(capsys, tmp_path):
    empty = tmp_path / "empty.obj"
    empty.write_text("")
    assert "empty" in _fail(["--object", "mesh", "--mesh", str(empty)], capsys, tmp_path)
    nan = tmp_path / "nan.obj"
    nan.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    assert "NaN" in _fail(["--object", "mesh", "--mesh", str(nan)], capsys, tmp_path)


def test_bad_models_are_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    _fail(["--hand", str(bad)], capsys, tmp_path)
    rigid = tmp_path / "rigid.xml"
    rigid.write_text('<mujoco><worldbody><body name="b"><geom size="0.01"/></body>'
                     "</worldbody></mujoco>")
    assert "hinge" in _fail(["--hand", str(rigid)], capsys, tmp_path)
    assert "nosuchtip" in _fail(["--hand", "shadow", "--fingertips", "nosuchtip", "x"],
                                capsys, tmp_path)


def _run(args, tmp_path):
    out = tmp_path / "out"
    assert cli.main([*args, *TINY, "--out", str(out)]) == 0
    with open(out / "result.json") as f:
        return json.load(f)


@pytest.mark.parametrize("args, kind", [
    (["--object", "sphere", "--radius", "1"], "sphere"),
    # the same path with another primitive: a minute of compiling on 2 cores
    pytest.param(["--object", "capsule", "--radius", "0.75", "--height", "2"], "capsule",
                 marks=pytest.mark.slow),
])
def test_object_kinds_run(args, kind, tmp_path):
    r = _run(args, tmp_path)
    assert r["object"]["type"] == kind and r["object"]["unit"] == "inch"
    assert np.isfinite(r["fitness"])
    # placed where the hand reaches, clear of the palm (the Salisbury palm is z <= 0)
    assert r["object"]["position"][2] > 0


@pytest.mark.slow  # the default suite runs a mesh from the CLI with the Allegro hand below
@pytest.mark.skipif(not os.path.exists(RANDOM_OBJ), reason="needs ../shared/objects")
def test_a_mesh_runs(tmp_path):
    r = _run(["--object", "mesh", "--mesh", RANDOM_OBJ], tmp_path)
    assert r["object"]["type"] == "mesh" and r["object"]["file"] == os.path.abspath(RANDOM_OBJ)
    assert np.isfinite(r["fitness"])


@pytest.mark.skipif(not os.path.exists(RANDOM_OBJ), reason="needs ../shared/objects")
def test_a_placed_mesh_is_the_mesh_loaded_there():
    """The CLI's mesh, placed where the hand reaches (moved after its tables were built), is
    the mesh loaded at that pose: the same vertices, distances, normals and sphere areas."""
    from jaxgrasp import config
    from jaxgrasp.meshes import load_mesh

    cfg = config.validate(config.RunConfig(object="mesh", mesh=RANDOM_OBJ, euler=(20, 0, 35)))
    hand = config.make_hand(cfg)
    placed = config.make_object(cfg, hand)
    g = placed.geometry()
    there = load_mesh(RANDOM_OBJ, position=g.position, rotation=g.rotation)
    np.testing.assert_allclose(g.vertices, there.geometry().vertices, atol=1e-9)
    centre = np.asarray(g.vertices).mean(0)
    pts = centre + np.random.default_rng(0).normal(scale=0.6, size=(64, 3))
    np.testing.assert_allclose(placed.signed_distance(pts), there.signed_distance(pts),
                               atol=2e-3)
    near = np.abs(np.asarray(there.signed_distance(pts))) < 0.4
    assert near.sum() >= 8
    np.testing.assert_allclose(placed.sphere_area(pts[near], 0.4),
                               there.sphere_area(pts[near], 0.4), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(placed.surface_normal(pts[near]),
                               there.surface_normal(pts[near]), atol=1e-3)


def _model_hand_record(r):
    """The keys a model hand's result.json adds (its model, root body, joints, fingertips)."""
    assert r["hand"]["model_file"] and os.path.exists(r["hand"]["model_file"])
    assert r["hand"]["root_body"] and len(r["fingertips"]) >= 2
    assert all(isinstance(v, float) for v in r["joints"].values()) and len(r["joints"]) >= 8
    np.testing.assert_allclose(np.asarray(r["object_in_root_body"]["position"]),
                               np.asarray(r["object"]["position"]) * 0.0254, rtol=1e-9)


# the default suite runs Allegro with a mesh below (its search compiles for a minute on two
# cores); these box runs of the model hands are the long checks
@pytest.mark.slow
@pytest.mark.parametrize("hand", [
    "shadow",
    pytest.param(ALLEGRO, marks=pytest.mark.skipif(not os.path.exists(ALLEGRO),
                                                   reason="needs ../shared/hands"))])
def test_model_hands_run(hand, tmp_path):
    r = _run(["--hand", hand, "--preset", "small"], tmp_path)
    _model_hand_record(r)
    assert r["object"]["size"] == [1.0, 1.0, 1.0]


@pytest.mark.parametrize("args", [
    pytest.param(["--hand", ALLEGRO, "--object", "mesh", "--mesh", LEMON],
                 marks=pytest.mark.skipif(not (os.path.exists(ALLEGRO) and os.path.exists(LEMON)),
                                          reason="needs ../shared/hands and ../shared/objects"),
                 id="allegro-mesh"),
    pytest.param(["--hand", "shadow", "--object", "cylinder", "--radius", "0.75", "--height",
                  "3"], marks=pytest.mark.slow, id="shadow-cylinder"),
])
def test_a_model_hand_grasps_validates_and_pictures_another_object(args, tmp_path):
    """A model hand with an object other than a box, from the CLI: the grasp, its three-view
    picture and its hold-test verdict (in MuJoCo, the object as its own geoms)."""
    out = tmp_path / "out"
    flags = [f for f in TINY if f != "--no-plots"]
    assert cli.main([*args, *flags, "--validate", "--out", str(out)]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["object"]["type"] == args[3] and r["object"]["unit"] == "inch"
    if args[3] == "mesh":
        assert r["object"]["file"] == os.path.abspath(args[5])
    assert np.isfinite(r["fitness"])
    _model_hand_record(r)
    v = r["validation"]
    assert isinstance(v["success"], bool) and len(v["directions"]) == 6
    assert np.isfinite(v["max_penetration"])
    assert (out / "grasp.png").stat().st_size > 10_000
