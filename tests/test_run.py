"""End-to-end tests of the command line: python -m jaxgrasp.run."""

import contextlib
import csv
import io
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxgrasp import run as cli
from jaxgrasp.config import build, default_cache_dir, use_compilation_cache
from jaxgrasp.evolve import GeneticSearch
from jaxgrasp.search import restart_keys, restart_ranking, restart_state

# The settings of every CLI search here (the restarts ones included, TINY below): runs of one
# problem and schedule compile the same programs, which the test run's persistent XLA cache
# then holds, so most runs here compile nothing.
SMALL = ["--population", "16", "--generations", "10", "--chunk", "5", "--no-progress"]


def run_cli(args, capsys):
    code = cli.main(args)
    out, err = capsys.readouterr()
    return code, out, err


def result_of(directory):
    with open(os.path.join(directory, "result.json")) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def small_run_and_stdout(tmp_path_factory):
    """The output folder of one SMALL run and what it printed."""
    out = tmp_path_factory.mktemp("run")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert cli.main([*SMALL, "--out", str(out)]) == 0
    return out, printed.getvalue()


@pytest.fixture(scope="module")
def small_run(small_run_and_stdout):
    return small_run_and_stdout[0]


def test_outputs_are_complete(small_run):
    r = result_of(small_run)
    for key in ("joint_angles", "fingertips", "distal_directions", "fingertip_radius",
                "sphere_radius", "max_penetration", "object", "fitness", "components",
                "weights", "feasible", "population", "generations", "seed", "evaluations",
                "wall_time_s", "jaxgrasp_version"):
        assert key in r, key
    assert np.asarray(r["joint_angles"]).shape == (3, 3)
    assert list(r["fingertips"]) == r["hand"]["fingertips"]
    assert np.asarray(list(r["fingertips"].values())).shape == (3, 3)
    assert r["unit"] == "inch" and r["hand"]["name"] == "salisbury"
    assert set(r["joints"]) == {f"{f}_{j}" for f in ("finger1", "finger2", "thumb")
                                for j in ("yaw", "proximal", "distal")}
    assert r["joints"]["thumb_distal"] == r["joint_angles"][2][2]
    np.testing.assert_allclose(np.linalg.norm(r["distal_directions"], axis=1), 1.0, atol=1e-5)
    assert r["object"]["type"] == "box" and np.asarray(r["object"]["rotation"]).shape == (3, 3)
    total = sum(r["weights"].get(k, 0.0) * v for k, v in r["components"].items())
    assert r["fitness"] == pytest.approx(total, rel=1e-5, abs=1e-5)
    assert r["population"] == 16 and r["generations"] == 10 and r["seed"] == 0
    with open(small_run / "history.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 10 and set(rows[0]) == {"generation", "best", "mean",
                                                "feasible_fraction"}
    best = [float(row["best"]) for row in rows]
    assert best == sorted(best) and best[-1] == pytest.approx(r["fitness"], rel=1e-5)
    for png in ("grasp.png", "convergence.png"):
        data = (small_run / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_summary_is_printed(small_run_and_stdout):
    """The summary lists the terms that carry weight (the paper's five), not the others."""
    out = small_run_and_stdout[1]
    assert "fitness" in out and "feasible" in out and "evaluations" in out
    assert "quality: Q1" in out and "force closure" in out and "fingertips touching" in out
    for term in ("sphere_area", "triangle_area", "angle_spread", "contact_planes",
                 "raccoon_angle"):
        assert term in out
    for term in ("epsilon ", "grasp_isotropy", "face_margin", "squeeze_rotation"):
        assert term not in out


def test_the_library_search_is_the_clis(small_run):
    """GraspProblem(hand, box).search(...).run(key(seed)) and problem.report give the CLI's
    grasp, fitness, components and quality at the same settings."""
    import jax

    import jaxgrasp

    problem = jaxgrasp.GraspProblem(
        jaxgrasp.salisbury_hand(), jaxgrasp.Box(size=(1.0, 1.0, 6.0), position=(0.0, 0.0, 3.75)))
    result = problem.search(population_size=16, generations=10).run(jax.random.key(0), 10)
    report = problem.report(result.best_genome)
    r = result_of(small_run)
    for key in ("joint_angles", "distal_directions", "fitness", "components",
                "weights", "rules", "quality"):
        assert report[key] == r[key], key
    assert report["fingertips"] == list(r["fingertips"].values())
    assert int(result.state.evaluations) == r["evaluations"]


def test_same_seed_same_angles_and_chunking_does_not_matter(tmp_path, small_run):
    """Neither the chunk (7: a remainder of 3) nor compiling the programs one after another
    instead of side by side in threads changes the result."""
    out = tmp_path / "again"
    assert cli.main([*SMALL, "--chunk", "7", "--compile-threads", "0", "--out", str(out),
                     "--no-plots"]) == 0
    assert result_of(out)["joint_angles"] == result_of(small_run)["joint_angles"]
    assert result_of(out)["fitness"] == result_of(small_run)["fitness"]
    other = tmp_path / "seed1"
    assert cli.main([*SMALL, "--seed", "1", "--out", str(other), "--no-plots"]) == 0
    assert result_of(other)["joint_angles"] != result_of(small_run)["joint_angles"]


def test_flags_and_toml(tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text("""
preset = "small"
[object]
size = [1.5, 1.0, 1.0]
euler = [0.0, 0.0, 30.0]
[fitness]
sphere_radius = 0.6
[weights]
triangle_area = 0.5
[search]
population = 30
generations = 10
seed = 3
""")
    # what main() resolves and builds before it searches (result.json copies these; the
    # other tests here check that it does): no search, nothing compiled
    cfg = cli.config_from_args(cli.parser().parse_args(
        ["--config", str(toml), "--size", "1.2", "1", "1", "--weights", "raccoon_angle=2"]))
    problem, box, search = build(cfg)
    assert cfg.preset == "small"
    assert list(cfg.size) == [1.2, 1.0, 1.0]  # the flag beats the file
    assert list(cfg.position) == [0.0, 0.0, 2.75]  # from the preset
    np.testing.assert_allclose(np.asarray(cfg.rotation())[0][:2],
                               [np.cos(np.pi / 6), -np.sin(np.pi / 6)], atol=1e-12)
    np.testing.assert_allclose(box.rotation, cfg.rotation(), atol=1e-7)
    assert cfg.sphere_radius == 0.6 and float(problem.params.sphere_radius) == np.float32(0.6)
    assert cfg.search.population_size == 30 and search.config.population_size == 30
    assert cfg.seed == 3 and cfg.generations == 10 and search.generations == 10
    assert problem.obj is box
    w = dict(problem.weights)
    assert w["triangle_area"] == 0.5 and w["raccoon_angle"] == 2.0 and w["sphere_area"] == 1.0


@pytest.mark.parametrize("args, message", [
    (["--preset", "huge"], "unknown preset"),
    (["--size", "-1", "1", "1"], "size[0] must be > 0"),
    (["--size", "nan", "1", "1"], "size[0] must be finite"),
    (["--population", "1"], "population must be >= 2"),
    (["--weights", "grip=1"], "unknown weight name"),
    (["--weights", "sphere_area"], "NAME=VALUE"),
    (["--config", "/nonexistent/x.toml"], "config file not found"),
    (["--sphere-radius", "0"], "sphere_radius must be > 0"),
    (["--generations", "-5"], "generations must be >= 0"),
    (["--hand", "cyborg"], "hand must be one of"),
    (["--bogus"], "unrecognized arguments"),
    (["--compile-threads", "-1"], "compile-threads must be >= 0, got -1"),
    (["--resume", "/nonexistent"], "no checkpoint"),
    (["--restarts", "0"], "restarts must be >= 1, got 0"),
    (["--restarts", "-3"], "restarts must be >= 1, got -3"),
    (["--restarts", "2.5"], "argument --restarts: invalid int value: '2.5'"),
    (["--restarts", "two"], "argument --restarts: invalid int value: 'two'"),
    (["--pick", "physics"], "pick = physics chooses among restarts: set restarts to 2 or more"),
    (["--restarts", "2", "--pick", "best"], "pick must be one of fitness, physics; got 'best'"),
    (["--objective", "hold-fc"], "objective must be one of paper, paper+epsilon, epsilon, "
                                 "physical, hold; got 'hold-fc'"),
])
def test_bad_input_is_one_clear_line(args, message, capsys):
    code, out, err = run_cli(args, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in err


@pytest.mark.parametrize("text, message", [
    ("population = [", "malformed TOML"),
    ("[search]\npopulaton = 10\n", "unknown key 'populaton'"),
    ("[object]\nsize = [1, 2]\n", "size must be three numbers"),
    ("[weights]\nsphere_area = 'big'\n", "must be a number"),
    ("colour = 'red'\n", "unknown key 'colour'"),
    ("[search]\nrestarts = 0\n", "restarts must be >= 1, got 0"),
    ("[search]\nrestarts = -1\n", "restarts must be >= 1, got -1"),
    ("[search]\nrestarts = 2.5\n", "restarts must be an integer, got 2.5"),
    ("[search]\nrestarts = 'many'\n", "restarts must be a number"),
    ("[search]\nrestarts = true\n", "restarts must be a number"),
])
def test_bad_toml_is_one_clear_line(tmp_path, text, message, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    code, out, err = run_cli(["--config", str(path)], capsys)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_interrupt_leaves_checkpoint_and_resume_equals_uninterrupted(tmp_path, monkeypatch,
                                                                     capsys, small_run):
    original = GeneticSearch.compile_run
    calls = {"n": 0}

    def flaky(self, *a, **kw):  # the second chunk is interrupted
        program = original(self, *a, **kw)

        def run(*args):
            calls["n"] += 1
            if calls["n"] == 2:
                raise KeyboardInterrupt
            return program(*args)
        return run

    monkeypatch.setattr(GeneticSearch, "compile_run", flaky)
    out = tmp_path / "interrupted"
    code, _, err = run_cli([*SMALL, "--out", str(out)], capsys)
    assert code == 130 and f"--resume {out}" in err
    assert (out / "checkpoint.npz").exists() and not (out / "result.json").exists()
    monkeypatch.setattr(GeneticSearch, "compile_run", original)
    code, _, _ = run_cli(["--resume", str(out), "--no-progress"], capsys)
    assert code == 0
    resumed, whole = result_of(out), result_of(small_run)
    assert resumed["joint_angles"] == whole["joint_angles"]
    assert resumed["generations"] == 10
    with open(out / "history.csv") as f:
        assert len(list(csv.DictReader(f))) == 10


def test_interrupt_during_the_initialisation(tmp_path, monkeypatch, capsys):
    """A first Ctrl-C before the first chunk (here: already requested when the loop starts)
    stops with generation 0 saved (resumable, as any checkpoint); a second one
    during the initialisation stops with nothing to save, in one line."""
    def requested(self):
        self.requested, self._previous = True, None

    with monkeypatch.context() as m:
        m.setattr(cli._StopOnInterrupt, "__init__", requested)
        out = tmp_path / "first"
        code, _, err = run_cli([*SMALL, "--out", str(out)], capsys)
    assert code == 130 and "interrupted at generation 0" in err
    _, state, history, _ = cli.load_checkpoint(str(out))  # resumable like any other
    assert int(state.generation) == 0 and bool(state.feasible.all()) and history["best"] == []

    original = GeneticSearch.lower_init

    class Interrupted:  # the initialisation's program: its compilation is interrupted
        def __init__(self, lowered):
            self.out_info = lowered.out_info

        def compile(self):
            raise KeyboardInterrupt

    monkeypatch.setattr(GeneticSearch, "lower_init",
                        lambda self, *a: Interrupted(original(self, *a)))
    out = tmp_path / "second"
    code, _, err = run_cli([*SMALL, "--out", str(out)], capsys)
    assert code == 130 and err.strip().splitlines()[-1] == (
        "jaxgrasp.run: interrupted during the initialisation; nothing to save")
    assert not (out / "checkpoint.npz").exists()


def test_ctrl_c_in_a_real_process(tmp_path):
    out = tmp_path / "sigint"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        # SMALL's population and chunk (its loop still compiles anew: the mutation schedule
        # depends on the 1e6 generations)
        [sys.executable, "-m", "jaxgrasp.run", "--population", "16", "--generations",
         "1000000", "--chunk", "5", "--no-plots", "--out", str(out)],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
        # as from a terminal: a pytest-xdist worker ignores SIGINT, and a child inherits that
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 240
    while not (out / "checkpoint.npz").exists() and time.time() < deadline:
        time.sleep(0.5)
    assert (out / "checkpoint.npz").exists()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Resume with: python -m jaxgrasp.run --resume" in err and "Traceback" not in err
    assert (out / "run_config.json").exists()


# -- restarts: the best of K independent searches --------------------------------------------
TINY = SMALL
K = 3


@pytest.fixture(scope="module")
def restarts_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("restarts")
    assert cli.main([*TINY, "--restarts", str(K), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def tiny():
    """``(problem, box, search)`` of the TINY settings (one search object: compiled once)."""
    return build(cli.config_from_args(cli.parser().parse_args(TINY)))


def _history(directory):
    with open(os.path.join(directory, "history.csv")) as f:
        return list(csv.DictReader(f))


def test_restarts_one_is_the_single_search(tmp_path, small_run, tiny):
    """--restarts 1 (the default) is the single search of --seed, written as before."""
    import jax

    out = tmp_path / "one"
    assert cli.main([*TINY, "--restarts", "1", "--out", str(out), "--no-plots"]) == 0
    r = result_of(out)
    assert set(r) == set(result_of(small_run))  # the same fields as a run without the flag
    assert set(r["search"]) == set(result_of(small_run)["search"])
    assert "restarts" not in r and "restarts" not in r["search"]
    with open(out / "run_config.json") as f:
        assert "restarts" not in json.load(f)["search"]  # readable by earlier versions
    # the grasp and history of the engine's search.run with jax.random.key(seed)
    problem, box, search = tiny
    single = search.run(jax.random.key(0), 10, box)
    assert r["joint_angles"] == np.asarray(single.best_genome, float).tolist()
    assert r["evaluations"] == int(single.state.evaluations)
    np.testing.assert_allclose([float(row["best"]) for row in _history(out)],
                               single.history.best, rtol=1e-6)


def test_restarts_report_the_best_search(restarts_run, tiny):
    """The winner is the engine's argmax over the K searches, and its grasp is what one search
    with its key (restart_keys(key(seed), K)[winner]) finds."""
    r = result_of(restarts_run)
    assert r["restarts"] == K and r["search"]["restarts"] == K
    assert len(r["restart_best_fitness"]) == K and len(r["restart_best_feasible"]) == K
    score = [f if ok and f is not None else -np.inf
             for f, ok in zip(r["restart_best_fitness"], r["restart_best_feasible"])]
    w = r["best_restart"]
    assert w == int(np.argmax(score))
    assert r["fitness"] == pytest.approx(r["restart_best_fitness"][w], rel=1e-5, abs=1e-6)
    import jax

    problem, box, search = tiny
    keys = restart_keys(jax.random.key(0), K)

    data = [tuple(np.ravel(jax.random.key_data(k)).tolist()) for k in keys]
    assert data[0] == tuple(np.ravel(jax.random.key_data(jax.random.key(0))).tolist())
    assert len(set(data)) == K  # restart 0 is the seed's own search, the others differ
    singles = [search.run(keys[i], 10, box) for i in range(K)]
    assert r["joint_angles"] == np.asarray(singles[w].best_genome, float).tolist()
    np.testing.assert_allclose(r["restart_best_fitness"],
                               [float(s.best_fitness) for s in singles], rtol=1e-5, atol=1e-6)
    assert r["evaluations"] == sum(int(s.state.evaluations) for s in singles)
    assert r["generations"] == 10
    rows = _history(restarts_run)  # the winning restart's history
    assert len(rows) == 10
    np.testing.assert_allclose([float(row["best"]) for row in rows], singles[w].history.best,
                               rtol=1e-5, atol=1e-6)
    assert (restarts_run / "convergence.png").exists() and (restarts_run / "grasp.png").exists()


def test_restarts_interrupt_and_resume_equal_uninterrupted(tmp_path, monkeypatch, capsys,
                                                           restarts_run):
    from jaxgrasp import evolve
    from jaxgrasp.evolve import load_state

    original = evolve.run_batch
    calls = {"n": 0}

    def flaky(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(*a, **kw)

    monkeypatch.setattr(evolve, "run_batch", flaky)
    out = tmp_path / "interrupted"
    code, _, err = run_cli([*TINY, "--restarts", str(K), "--out", str(out), "--no-plots"],
                           capsys)
    assert code == 130 and "interrupted at generation 5" in err and f"--resume {out}" in err
    saved = load_state(out / "checkpoint.npz")
    assert saved.population.shape[0] == K and list(saved.generation) == [5] * K
    monkeypatch.setattr(evolve, "run_batch", original)
    code, _, _ = run_cli(["--resume", str(out), "--no-progress", "--no-plots"], capsys)
    assert code == 0
    resumed, whole = result_of(out), result_of(restarts_run)
    for key in ("joint_angles", "fitness", "restarts", "best_restart", "restart_best_fitness",
                "restart_best_feasible", "evaluations", "generations"):
        assert resumed[key] == whole[key], key
    assert _history(out) == _history(restarts_run)


def test_resume_rejects_a_checkpoint_of_other_restarts(tmp_path, capsys, restarts_run):
    import shutil

    out = tmp_path / "r"
    shutil.copytree(restarts_run, out)
    config = json.loads((out / "run_config.json").read_text())
    config["search"]["restarts"] = 4
    (out / "run_config.json").write_text(json.dumps(config))
    code, _, err = run_cli(["--resume", str(out)], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "does not hold the 4 restart(s)" in err


def test_restarts_from_toml(tmp_path):
    from jaxgrasp.config import load_toml, resolve

    path = tmp_path / "r.toml"
    path.write_text("[search]\nrestarts = 4\n")
    assert resolve(toml=load_toml(path)).restarts == 4
    assert resolve(toml=load_toml(path), flags={"search": {"restarts": 2}}).restarts == 2
    assert resolve().restarts == 1


def test_restarts_from_toml_pick(tmp_path):
    from jaxgrasp.config import load_toml, resolve

    path = tmp_path / "r.toml"
    path.write_text('[search]\nrestarts = 3\npick = "physics"\n')
    assert resolve(toml=load_toml(path)).pick == "physics"
    assert resolve().pick == "fitness"
    assert "pick" not in resolve().search_table()  # run_config.json as before


def test_pick_physics_reports_the_best_restart_that_holds(tmp_path, capsys, restarts_run, tiny):
    """--pick physics hold-tests every restart's best grasp and reports the best one, in the
    engine's ranking, that holds (the engine's best when none does)."""
    from jaxgrasp.physics import validate_grasp

    out = tmp_path / "pick"
    code, text, _ = run_cli([*TINY, "--restarts", str(K), "--pick", "physics", "--out", str(out),
                             "--no-plots"], capsys)
    assert code == 0 and "pick physics:" in text
    r = result_of(out)
    held = r["restart_physics_success"]
    assert r["pick"] == "physics" and len(held) == K
    _, state, _, _ = cli.load_checkpoint(str(restarts_run))  # the same K searches
    problem, box, search = tiny
    order = restart_ranking(search, state)
    assert order[0] == result_of(restarts_run)["best_restart"]
    for i in range(K):  # the verdicts are those of the hold test of each restart's grasp
        q = search.genome(restart_state(state, i).best_genome)
        assert validate_grasp(problem.hand, box, q).success == held[i]
    expect = next((i for i in order if held[i]), order[0])
    assert r["best_restart"] == expect
    winner = restart_state(state, expect)
    assert r["joint_angles"] == np.asarray(search.genome(winner.best_genome), float).tolist()


def test_compilation_cache_settings(tmp_path, monkeypatch):
    import jax

    assert cli.parser().parse_args(["--no-cache"]).no_cache
    with pytest.raises(cli.ConfigError):
        cli.parser().parse_args(["--no-cache", "--cache-dir", "x"])
    monkeypatch.setenv("JAXGRASP_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == str(tmp_path / "c")
    monkeypatch.delenv("JAXGRASP_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == os.path.join(str(tmp_path), "jaxgrasp", "xla")
    before = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        assert use_compilation_cache(None) is None  # --no-cache: stays off
        assert jax.config.jax_compilation_cache_dir is None
        (tmp_path / "file").write_text("")
        assert use_compilation_cache(str(tmp_path / "file" / "d")) is None  # cannot be made
        d = str(tmp_path / "d")
        assert use_compilation_cache(d) == d and os.path.isdir(d)
        assert jax.config.jax_compilation_cache_dir == d
        assert use_compilation_cache(str(tmp_path / "e")) == d  # one configured: kept
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_run_config_round_trip_and_the_search_table(tmp_path):
    """Every [search] key of the TOML reaches the GA settings (SearchConfig) or the run's,
    and run_config.json's table reads back into the same config."""
    from jaxgrasp.config import SEARCH_KEYS, RunConfig, load_toml, resolve

    path = tmp_path / "s.toml"
    path.write_text("[search]\npopulation = 30\ngenerations = 12\nseed = 4\nnum_elites = 3\n"
                    "tournament_size = 4\ncrossover = 'uniform'\ncrossover_rate = 0.8\n"
                    "crossover_groups = 2\nmutation = 'uniform'\nmutation_rate = 0.2\n"
                    "mutation_scale = 0.2\nmutation_scale_final = 0.02\nbounds = 'clip'\n"
                    "chunk = 5\nrestarts = 2\npick = 'physics'\ncandidates = 4\n"
                    "candidate_distance = 0.3\nsqueeze = 'balanced'\n")
    cfg = resolve(toml=load_toml(path))
    assert cfg.search.population_size == 30 and cfg.search.num_elites == 3
    assert cfg.search.crossover == "uniform" and cfg.search.bounds == "clip"
    assert (cfg.generations, cfg.seed, cfg.chunk, cfg.restarts, cfg.pick, cfg.candidates,
            cfg.candidate_distance, cfg.squeeze) == (12, 4, 5, 2, "physics", 4, 0.3, "balanced")
    table = cfg.search_table()
    assert tuple(table) == SEARCH_KEYS and table["population"] == 30
    assert table["mutation_scale_final"] == 0.02
    assert RunConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    _, _, search = build(cfg)
    assert search.generations == 12 and search.config.tournament_size == 4
    assert float(search.config.mutation_scale(12)) == pytest.approx(0.02)
