"""Meshes: loading rules, exact sphere areas against a float64 disc-triangle reference, the
signed-distance grid's measured error, the contact-plane rule, the fitness on a mesh."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from _reference import (
    mesh_sphere_area_ref,
    point_triangle_distance_ref,
    sphere_area_ref,
)

from jaxgrasp.meshes import disc_triangle_area, load_mesh, triangle_frames
from jaxgrasp.objects import Box, GraspObject

#: Stated bounds of the signed-distance grid (grid_step 0.125 in) for points within 0.5 in
#: of the surface, in: 95th percentile and maximum of |grid - exact|.
GRID_P95, GRID_MAX = 0.05, 0.08
HOUSEHOLD = ["bottle", "can", "lemon", "milk", "bread", "cereal"]
RANDOM = ["005", "257", "551"]
_CACHE = {}


def _load(path, **kw):
    key = (str(path), tuple(sorted(kw.items())))
    if key not in _CACHE:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _CACHE[key] = load_mesh(path, **kw)
    return _CACHE[key]


@pytest.fixture(scope="module")
def box_mesh(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "box.stl"
    trimesh.creation.box(extents=(2.0, 1.5, 1.0)).export(path)
    return load_mesh(path, unit="in", position=(0.0, 0.0, 3.0))


def _triangles(m):
    g = m.geometry()
    return g.vertices[np.asarray(g.faces)]


def _near_surface(m, n, seed, max_offset):
    g = m.geometry()
    tm = trimesh.Trimesh(g.vertices, g.faces, process=False)
    pts, _ = trimesh.sample.sample_surface(tm, n, seed=seed)
    rng = np.random.default_rng(seed)
    off = rng.normal(size=(n, 3))
    off *= (rng.uniform(0, 1, n) * max_offset / np.linalg.norm(off, axis=1))[:, None]
    return pts + off


def _check_areas(m, n=24, seed=0):
    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.375, 0.5, n)
    cents = _near_surface(m, n, seed, 0.9 * radius)
    got = np.asarray(m.sphere_area(jnp.asarray(cents, jnp.float32),
                                   jnp.asarray(radius, jnp.float32)))
    tri = _triangles(m)
    ref = np.array([mesh_sphere_area_ref(tri, c, r) for c, r in zip(cents, radius, strict=True)])
    err = np.abs(got - ref) / (math.pi * radius**2)
    return err.max()


# the disc's centre inside, at a vertex, on an edge, on an edge's line, far outside; radii from
# a sliver to the whole triangle
_DISC_CENTRES = [(0.3, 0.2), (0.0, 0.0), (1.0, 0.0), (0.5, 0.0), (2.5, 0.0), (0.4, 0.9),
                 (-0.7, -0.4), (3.0, 3.0)]


@pytest.mark.parametrize("centre", _DISC_CENTRES)
def test_disc_triangle_area_matches_the_float64_reference(centre):
    tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.3, 0.8, 0.0]])
    frame = jnp.asarray(triangle_frames(tri[None]), jnp.float32)
    c = np.array([*centre, 0.0])
    for r in (1e-3, 0.05, 0.3, 0.7, 1.5, 4.0):
        d = c - tri[0]
        px, py = float(d @ np.asarray(frame[0, 3:6])), float(d @ np.asarray(frame[0, 6:9]))
        got = float(disc_triangle_area(jnp.float32(r * r), jnp.float32(px), jnp.float32(py),
                                       frame[0]))
        ref = mesh_sphere_area_ref(tri[None], c, r)
        assert abs(got - ref) <= 1e-6 + 1e-5 * math.pi * r * r, (centre, r, got, ref)


def test_reference_disc_triangle_agrees_with_the_exact_box_area():
    tm = trimesh.creation.box(extents=(2.0, 1.5, 1.0))
    tri = tm.vertices[tm.faces]
    rng = np.random.default_rng(0)
    for _ in range(20):
        c = rng.uniform(-1.3, 1.3, 3)
        r = rng.uniform(0.3, 1.0)
        ref = sphere_area_ref((2.0, 1.5, 1.0), np.zeros(3), np.eye(3), c, r)
        assert abs(mesh_sphere_area_ref(tri, c, r) - ref) < 1e-9


def test_box_mesh_equals_the_box(box_mesh):
    m = box_mesh
    assert isinstance(m, GraspObject)
    box = Box((2.0, 1.5, 1.0), position=(0.0, 0.0, 3.0))
    rng = np.random.default_rng(1)
    cents = jnp.asarray(_near_surface(m, 40, 1, 0.45), jnp.float32)
    np.testing.assert_allclose(m.sphere_area(cents, 0.45), box.sphere_area(cents, 0.45),
                               atol=2e-4)
    np.testing.assert_allclose(m.signed_distance(cents), box.signed_distance(cents), atol=1e-4)
    near = np.asarray(jnp.abs(box.signed_distance(cents)) < 0.45)
    np.testing.assert_allclose(np.asarray(m.closest_point(cents))[near],
                               np.asarray(box.closest_point(cents))[near], atol=1e-4)
    del rng
    # the contact-plane rule: face 1, edge 2, corner 3, outside 0
    pts = jnp.array([[1.0, 0, 3.0], [1.0, 0.75, 3.0], [1.0, 0.75, 3.5], [2.0, 0, 3.0]],
                    jnp.float32)
    np.testing.assert_array_equal(m.contact_planes(pts, 0.3), [1, 2, 3, 0])
    np.testing.assert_array_equal(m.contact_planes(pts, 0.3), box.contact_planes(pts, 0.3))
    # margins: the face centre is 0.5 in from the nearest edge, an edge 0
    np.testing.assert_allclose(m.contact_margin(pts[:2] + jnp.array([0.2, 0, 0])),
                               [0.5, 0.0], atol=1e-5)
    g = m.geometry()
    assert g.kind == "mesh" and abs(g.volume - 3.0) < 1e-6 and len(g.pieces) == 1


def test_posed_mesh_follows_the_posed_box(box_mesh):
    rot = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    pos = np.array([0.5, -0.2, 2.0])
    m = jax.jit(lambda o, p, r: o.posed(p, r))(box_mesh, pos, rot)
    box = Box((2.0, 1.5, 1.0), position=pos, rotation=rot)
    cents = jnp.asarray(pos + np.random.default_rng(8).normal(size=(30, 3)) * 0.8, jnp.float32)
    np.testing.assert_allclose(m.sphere_area(cents, 0.4), box.sphere_area(cents, 0.4),
                               atol=2e-4)
    ref = np.asarray(box.signed_distance(cents))
    near = np.abs(ref) < 0.45
    np.testing.assert_allclose(np.asarray(m.signed_distance(cents))[near], ref[near],
                               atol=1e-4)
    far = np.asarray(m.signed_distance(cents))[~near]     # saturated at max_radius
    assert np.all((np.abs(far) >= 0.45) & (np.sign(far) == np.sign(ref[~near])))
    np.testing.assert_allclose(m.center, pos, atol=1e-5)
    np.testing.assert_allclose(m.geometry().position, pos, atol=1e-6)


def test_curved_patch_counts_one_plane(tmp_path):
    path = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=3, radius=1.5).export(path)
    m = load_mesh(path, unit="in")
    pts = jnp.asarray(_near_surface(m, 20, 2, 0.2), jnp.float32)
    np.testing.assert_array_equal(m.contact_planes(pts, 0.4), 1.0)
    assert _check_areas(m, 12) < 0.02


def test_household_meshes(shared_objects):
    for name in HOUSEHOLD:
        m = _load(shared_objects / "household" / f"{name}.obj")
        err = _check_areas(m, 16, seed=3)
        assert err < 0.02, (name, err)


def test_random_meshes_and_pieces(shared_objects):
    import json

    manifest = json.loads((shared_objects / "random" / "objects.json").read_text())
    by_file = {o["file"]: o for o in manifest["objects"]}
    for name in RANDOM:
        m = _load(shared_objects / "random" / f"{name}.obj")
        err = _check_areas(m, 16, seed=4)
        assert err < 0.02, (name, err)
        g = m.geometry()
        entry = by_file[f"{name}.obj"]
        assert len(g.pieces) == entry["n_pieces"]
        np.testing.assert_allclose(g.volume, entry["volume_m3"] * 39.37007874**3, rtol=0.01)
        assert g.source["unit"] == "m" and g.source["file"].endswith(f"{name}.obj")
        np.testing.assert_allclose(np.ptp(g.vertices, axis=0),
                                   np.asarray(entry["extents_m"]) * 39.37007874, rtol=1e-4)


@pytest.mark.parametrize("name", ["household/can", "household/bottle", "random/005"])
def test_signed_distance_grid_error_is_within_the_stated_bound(shared_objects, name):
    m = _load(shared_objects / f"{name}.obj")
    pts = _near_surface(m, 300, 5, 0.5)
    exact = point_triangle_distance_ref(pts, _triangles(m))
    grid = np.abs(np.asarray(m.grid_sdf(jnp.asarray(pts, jnp.float32))))
    err = np.abs(grid - exact)
    print(f"{name}: grid |error| p95 {np.percentile(err, 95):.4f} max {err.max():.4f} in")
    assert np.percentile(err, 95) < GRID_P95 and err.max() < GRID_MAX, name
    # the query path is exact within max_radius
    sd = np.abs(np.asarray(m.signed_distance(jnp.asarray(pts, jnp.float32))))
    near = exact < 0.49
    np.testing.assert_allclose(sd[near], exact[near], atol=2e-5)


def test_segment_distance_on_a_mesh(box_mesh):
    box = Box((2.0, 1.5, 1.0), position=(0.0, 0.0, 3.0))
    rng = np.random.default_rng(7)
    a = rng.normal(size=(30, 3)) * 0.8 + [0, 0, 3.0]
    b = a + rng.normal(size=(30, 3)) * 0.7
    ac = tuple(jnp.asarray(a[:, i], jnp.float32) for i in range(3))
    bc = tuple(jnp.asarray(b[:, i], jnp.float32) for i in range(3))
    got = np.asarray(jax.jit(box_mesh.segment_signed_distance_c)(ac, bc))
    ref = np.asarray(box.segment_signed_distance_c(ac, bc))
    near = (ref < 0.45) & (ref > 0)        # outside: what the link rule tests
    np.testing.assert_allclose(got[near], ref[near], atol=0.01)   # the grid's error
    inside = ref <= 0                      # inside: the grid's minimum, off its ridges
    np.testing.assert_allclose(got[inside], ref[inside], atol=0.03)
    gap2 = np.asarray(box_mesh.segment_gap2_c(ac, bc))
    np.testing.assert_allclose(gap2, np.maximum(got, 0) ** 2, atol=1e-5)


def test_jit_vmap_fitness_and_tiny_search(shared_objects):
    from jaxgrasp.problem import GraspProblem

    m = _load(shared_objects / "household" / "milk.obj", position=(0.0, 0.0, 3.0))
    x = jnp.asarray(_near_surface(m, 8, 6, 0.3), jnp.float32)
    np.testing.assert_allclose(jax.vmap(m.signed_distance)(x), m.signed_distance(x), atol=1e-6)
    np.testing.assert_allclose(jax.jit(lambda o, x: o.sphere_area(x, 0.4))(m, x),
                               m.sphere_area(x, 0.4), rtol=1e-5, atol=1e-6)
    problem = GraspProblem(obj=m)
    q = jax.random.uniform(jax.random.key(0), (8, *problem.genome_shape),
                           minval=problem.lower, maxval=problem.upper)
    value, _ = jax.jit(jax.vmap(problem.fitness))(q)
    assert np.all(np.isfinite(value))
    result = problem.search(10, population_size=16).run(jax.random.key(1), 10)
    assert np.isfinite(float(result.best_fitness))


def _write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize("case, match", [
    ("missing", "does not exist"), ("extension", "unsupported extension"),
    ("empty", "no triangles"), ("nan", "NaN or inf"), ("scale0", "scale"),
    ("scale-", "scale"), ("unit", "unit"), ("radius0", "max_radius"),
])
def test_bad_inputs_raise(tmp_path, case, match):
    good = _write(tmp_path / "tri.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    args = {
        "missing": (tmp_path / "nope.obj", {}),
        "extension": (_write(tmp_path / "tri.xyz", "0 0 0\n"), {}),
        "empty": (_write(tmp_path / "empty.obj", ""), {}),
        "nan": (_write(tmp_path / "nan.obj", "v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"), {}),
        "scale0": (good, {"scale": 0.0}),
        "scale-": (good, {"scale": -2.0}),
        "unit": (good, {"unit": "cm"}),
        "radius0": (good, {"max_radius": 0.0}),
    }[case]
    with pytest.raises(ValueError, match=match):
        load_mesh(args[0], **args[1])


def test_the_tables_serve_the_runs_sphere_radius(box_mesh, tmp_path):
    """A sphere larger than the mesh's tables serve is refused by the problem (its area would
    be NaN); the CLI's mesh is loaded with tables for the run's largest sphere."""
    from jaxgrasp import config
    from jaxgrasp.fitness import FitnessParams
    from jaxgrasp.problem import GraspProblem

    with pytest.raises(ValueError, match="max_radius >= 0.6"):
        GraspProblem(obj=box_mesh, params=FitnessParams(sphere_radius=jnp.float32(0.6)))
    path = tmp_path / "box.stl"
    trimesh.creation.box(extents=(3.0, 3.0, 6.0)).export(path)
    for radius, served in [(0.6, 0.6), (0.4, 0.5)]:
        cfg = config.resolve(flags=dict(object="mesh", mesh=str(path), scale=0.0254,
                                        sphere_radius=radius))
        problem, obj, _ = config.build(cfg)
        assert obj.info.max_radius == pytest.approx(served)
        tip = np.asarray(obj.center) + [1.5 + 0.5 * radius, 0.0, 0.0]   # half in a face
        area = float(obj.sphere_area(jnp.asarray(tip, jnp.float32), radius))
        assert area == pytest.approx(math.pi * 0.75 * radius**2, rel=1e-4)


def test_single_nonconvex_mesh_warns_and_uses_its_hull(tmp_path):
    path = tmp_path / "l.stl"
    a = trimesh.creation.box(extents=(2, 1, 1))
    b = trimesh.creation.box(extents=(1, 2, 1))
    b.apply_translation((0.5, 0.5, 0))
    trimesh.util.concatenate([a, b]).export(path)
    with pytest.warns(UserWarning, match="convex hull"):
        m = load_mesh(path, unit="in")
    assert len(m.geometry().pieces) == 1


# ----------------------------------------------------------------------------- buckets


#: A quarter turn about z (hand from file).
_QUARTER_TURN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _box_file(path, extents, split=()):
    """A box mesh file; ``split``: faces cut in three at their centroid (more triangles, the
    same box, still closed)."""
    tm = trimesh.creation.box(extents=extents)
    verts, faces = list(tm.vertices), [f for i, f in enumerate(tm.faces) if i not in split]
    for i in split:
        a, b, c = tm.faces[i]
        verts.append(tm.vertices[tm.faces[i]].mean(0))
        g = len(verts) - 1
        faces += [[a, b, g], [b, c, g], [c, a, g]]
    trimesh.Trimesh(np.asarray(verts), np.asarray(faces), process=False).export(path)
    return path


def _queries(m, n=200, seed=11):
    """Random hand-frame points around ``m``: near the surface, within the grid and beyond it."""
    g = m.geometry()
    lo, hi = g.vertices.min(0), g.vertices.max(0)
    rng = np.random.default_rng(seed)
    far = rng.uniform(lo - 1.5, hi + 1.5, (n // 2, 3))
    return jnp.asarray(np.concatenate([_near_surface(m, n - n // 2, seed, 0.6), far]),
                       jnp.float32)


@jax.jit
def _every_query(m, x):
    """Every query of a mesh at points ``x [P, 3]`` (one program)."""
    half = x.shape[0] // 2
    ends = tuple(x[:half, i] for i in range(3)), tuple(x[half:, i] for i in range(3))
    q = m.sphere_query(tuple(x.T), tuple(jnp.full(x.shape[0], v) for v in (0.0, 0.6, 0.8)),
                       0.4)
    out = {name: getattr(m, name)(x) for name in ("signed_distance", "closest_point",
                                                  "surface_normal", "grid_sdf",
                                                  "contact_margin")}
    out.update({f"area {r}": m.sphere_area(x, r) for r in (0.3, 0.5)})
    out.update({f"planes {r}": m.contact_planes(x, r) for r in (0.3, 0.5)})
    out.update(contacts=m.fingertip_contacts(x, 0.375),
               segment=m.segment_signed_distance_c(*ends),
               query_sdf=m.query_signed_distance(q),
               query_d2=m.query_surface_distance2(q),
               query_split=m.query_normal_split(q),
               query_area=m.query_sphere_area(q, 0.4),
               query_planes=m.query_planes_within(q, 0.09),
               moved=m.posed(x[0], _QUARTER_TURN).signed_distance(x),
               pose=m.pose())
    return out


@pytest.fixture(scope="module")
def ball_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "ball.ply"
    trimesh.creation.icosphere(subdivisions=2, radius=1.2).export(path)
    return path


_BALL_POSE = dict(unit="in", position=(0.3, -0.2, 2.5), rotation=_QUARTER_TURN)


@pytest.mark.parametrize("shape", ["box", "ball"])
def test_padded_tables_give_the_same_results(box_mesh, ball_path, tmp_path, shape):
    if shape == "box":
        path = _box_file(tmp_path / "box.stl", (2.0, 1.5, 1.0))
        padded, kw = box_mesh, dict(unit="in", position=(0.0, 0.0, 3.0))
    else:
        path, kw = ball_path, _BALL_POSE
        padded = load_mesh(path, **kw)
    plain = load_mesh(path, bucket=False, **kw)
    # the tables are padded (the test means something), the layout is the same
    assert plain.tris.shape[0] == len(plain.info.faces) + 1
    assert padded.tris.shape[0] > plain.tris.shape[0]
    assert padded.k >= plain.k and padded.k % 8 == 0
    assert padded.cells.shape[0] > plain.cells.shape[0]
    assert all(a > b for a, b in zip(padded.sdf.shape[:3], plain.sdf.shape[:3], strict=True))
    for a, b in zip(jax.tree.leaves(padded.layout), jax.tree.leaves(plain.layout), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(plain.layout.grid_cells), plain.sdf.shape[:3])
    assert np.prod(np.asarray(plain.layout.cell_dims)) == plain.cells.shape[0]

    x = _queries(plain)
    got, ref = _every_query(padded, x), _every_query(plain, x)
    for name in ref:
        for a, b in zip(jax.tree.leaves(got[name]), jax.tree.leaves(ref[name]), strict=True):
            if "planes" in name:
                np.testing.assert_array_equal(a, b, err_msg=name)
            else:
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-5, err_msg=name)


def test_meshes_of_one_bucket_share_one_program(ball_path, tmp_path):
    """Two different boxes (sizes, triangle counts, poses) in one bucket lower to the same
    program; a mesh of another bucket lowers to another one and is right too."""
    cube = load_mesh(_box_file(tmp_path / "a.stl", (1.0, 1.0, 1.0)), unit="in",
                     position=(0.0, 0.0, 3.0))
    other = load_mesh(_box_file(tmp_path / "b.stl", (1.1, 0.9, 1.2), split=(0,)),
                      unit="in", position=(0.5, -0.2, 2.5), rotation=_QUARTER_TURN)
    assert len(cube.info.faces) == 12 and len(other.info.faces) == 14
    for a, b in zip(jax.tree.leaves(cube), jax.tree.leaves(other), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    x = _queries(cube, 64)
    text = _every_query.lower(cube, x).as_text()
    assert _every_query.lower(other, x).as_text() == text

    ball = load_mesh(ball_path, **_BALL_POSE)
    assert ball.tris.shape != cube.tris.shape
    assert _every_query.lower(ball, x).as_text() != text
    for m, ref in ((cube, Box((1.0, 1.0, 1.0), position=(0.0, 0.0, 3.0))),
                   (other, Box((1.1, 0.9, 1.2), position=(0.5, -0.2, 2.5),
                               rotation=_QUARTER_TURN))):
        x = _queries(m, 64)
        got = _every_query(m, x)
        exact = np.asarray(ref.signed_distance(x))
        near = np.abs(exact) < 0.45
        np.testing.assert_allclose(np.asarray(got["signed_distance"])[near], exact[near],
                                   atol=1e-4)
        np.testing.assert_allclose(got["area 0.3"], ref.sphere_area(x, 0.3), atol=2e-4)
        np.testing.assert_array_equal(got["planes 0.3"], ref.contact_planes(x, 0.3))
    x = _queries(ball)               # the shapes of the padded-tables test: compiled there
    exact = point_triangle_distance_ref(np.asarray(x), _triangles(ball))
    near = exact < 0.49
    np.testing.assert_allclose(np.abs(_every_query(ball, x)["signed_distance"])[near],
                               exact[near], atol=2e-5)
