"""The public API: the package's exports, every module's ``__all__``, the README's grasp
search (run as written: it reproduces the CLI's default grasp), the search's schedule."""

import contextlib
import importlib
import io
import pkgutil
import sys

import jax
import numpy as np
import pytest

import jaxgrasp

EXPORTS = {
    # the grasp search
    "GraspProblem", "GraspSearch", "OBJECTIVES", "objective_weights", "FitnessParams",
    "GraspContext", "TERMS", "RULES",
    # restarts
    "restart_keys", "run_restarts", "best_restart", "restart_state", "physics_pick",
    # candidates
    "candidate_grasps", "archive_state", "run_archived",
    # the engine
    "GeneticSearch", "SearchConfig", "EvolutionState", "History", "RunResult", "run_batch",
    "save_state", "load_state",
    # hands, objects, kinematics
    "Hand", "make_hand", "salisbury_hand", "get_hand", "Box", "Sphere", "Cylinder", "Capsule",
    "Ellipsoid", "make_object", "describe_object", "Kinematics", "forward_kinematics",
    # metrics
    "ContactModel", "contacts_from_box", "epsilon_quality", "force_closure", "grasp_matrix",
    "grasp_isotropy_term", "min_singular_value",
    # physics (the physics extra) and pictures, imported on first use
    "ValidationConfig", "ValidationResult", "validate_grasp", "validate_many", "validation_pool",
    "from_mjcf",
    "load_mesh",
    "plot_convergence", "plot_grasp",
}

# The README's grasp search, verbatim (README.md shows this block).
SNIPPET = '''\
import jax
import jaxgrasp

hand = jaxgrasp.salisbury_hand()
box = jaxgrasp.Box(size=(1.0, 1.0, 6.0), position=(0.0, 0.0, 3.75))  # inches
problem = jaxgrasp.GraspProblem(hand, box, objective="paper")
search = problem.search(population_size=400, generations=5000)  # the CLI's GA settings
result = search.run(jax.random.key(0), 5000)  # = python -m jaxgrasp.run --seed 0
report = problem.report(result.best_genome)
print(report["fitness"], report["feasible"], report["quality"]["epsilon"])
'''

# result.json of the CLI's default job (`python -m jaxgrasp.run --out DIR`: the paper's
# Example 1, population 400, 5000 generations, seed 0) on the CPU
CLI_DEFAULT = {
    "fitness": 11.497516632080078,
    "joint_angles": [[0.14887690544128418, -0.47123217582702637, 2.018946409225464],
                     [7.152557373046875e-07, -0.6262155771255493, 2.197011709213257],
                     [1.3069692850112915, -0.45005810260772705, 1.9706746339797974]],
    "quality": {"all_spheres_touch": True, "epsilon": 0.10941176861524582,
                "fingers_touching": 3.0, "force_closure": True,
                "grasp_isotropy": 0.3237961232662201},
    "feasible": True,
    "evaluations": 3988756,
}


def test_top_level_exports_are_the_curated_list():
    assert len(jaxgrasp.__all__) == len(set(jaxgrasp.__all__))
    assert set(jaxgrasp.__all__) == EXPORTS
    for name in jaxgrasp.__all__:
        assert getattr(jaxgrasp, name) is not None, name
    assert set(jaxgrasp.__all__) <= set(dir(jaxgrasp))


def test_every_modules_all_is_true():
    modules = [m.name for m in pkgutil.iter_modules(jaxgrasp.__path__)]
    assert {"evolve", "problem", "search", "objectives", "config", "run"} <= set(modules)
    for name in modules:
        try:
            module = importlib.import_module(f"jaxgrasp.{name}")
        except ModuleNotFoundError as e:  # an optional package that is not installed
            assert e.name.split(".")[0] != "jaxgrasp", e
            continue
        names = getattr(module, "__all__", [])
        assert len(names) == len(set(names)), name
        missing = [n for n in names if not hasattr(module, n)]
        assert not missing, (name, missing)


def test_a_missing_physics_package_is_one_line_naming_the_extra(monkeypatch, capsys):
    from jaxgrasp import validate

    monkeypatch.setitem(sys.modules, "mujoco", None)  # "import mujoco" now fails
    monkeypatch.delitem(sys.modules, "jaxgrasp.physics", raising=False)
    monkeypatch.delitem(vars(jaxgrasp), "validate_grasp", raising=False)  # a cached lazy name
    with pytest.raises(ImportError, match=r"validate_grasp needs mujoco: pip install "
                                          r"'jaxgrasp\[physics\]'"):
        jaxgrasp.validate_grasp  # noqa: B018
    assert validate.main(["result.json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: the hold test needs mujoco: pip install 'jaxgrasp[physics]'"]


def test_the_search_runs_its_whole_schedule():
    """The mutation schedule spans problem.search(generations=G): a run from scratch runs G
    generations, a continued one may not pass G; anything else is an error, before any
    compilation."""
    problem = jaxgrasp.GraspProblem(obj=jaxgrasp.Box((1.0, 1.0, 1.0), (0.0, 0.0, 2.75)))
    search = problem.search(population_size=8, generations=6)
    assert isinstance(search, jaxgrasp.GeneticSearch) and search.fitness_args == (problem.obj,)
    assert search.check_generations() == 6 and search.check_generations(6) == 6
    with pytest.raises(ValueError, match="spans 6 generations.*must run all of them, not 5"):
        search.run(jax.random.key(0), 5)
    with pytest.raises(ValueError, match="generations=7 for a run of 7"):
        search.compile_run(jax.random.key(0), 7)
    state = jaxgrasp.EvolutionState(*[jax.numpy.int32(4)] * 8)  # at generation 4
    assert search.check_generations(None, state) == 2 and search.check_generations(1, state) == 1
    with pytest.raises(ValueError, match="continuing generation 4 may run at most 2, not 3"):
        search.run(jax.random.key(0), 3, state=state)
    shapes = jax.eval_shape(lambda: state)  # a state of shapes only: the length is checked
    assert search.check_generations(6, shapes) == 6
    with pytest.raises(ValueError, match="spans 6"):
        search.check_generations(7, shapes)
    with pytest.raises(ValueError, match="maximise"):
        problem.search(maximize=False)


def test_the_readme_grasp_search_is_the_clis_default_grasp():
    """The README's ten lines run as written and find the CLI's default grasp (the full
    400 x 5000 run: the only one in the suite): bit for bit on the processor that recorded
    it; elsewhere XLA's code for that processor rounds the last bits differently, the search
    ends on a neighbouring genome (the same fitness to 1e-5, the joints to 2e-3 rad, the
    quality measures to 5 %)."""
    printed = io.StringIO()
    namespace = {}
    with contextlib.redirect_stdout(printed):
        exec(compile(SNIPPET, "README.md", "exec"), namespace)
    report, result = namespace["report"], namespace["result"]
    assert printed.getvalue().split() == [str(report["fitness"]), "True",
                                          str(report["quality"]["epsilon"])]
    if jax.default_backend() != "cpu":
        pytest.skip("the CLI's default grasp was recorded on the CPU")
    assert report["feasible"] == CLI_DEFAULT["feasible"]
    np.testing.assert_allclose(report["fitness"], CLI_DEFAULT["fitness"], rtol=1e-5)
    np.testing.assert_allclose(report["joint_angles"], CLI_DEFAULT["joint_angles"], atol=2e-3)
    for key, value in CLI_DEFAULT["quality"].items():
        if isinstance(value, bool):
            assert report["quality"][key] == value, key
        else:
            np.testing.assert_allclose(report["quality"][key], value, rtol=5e-2, err_msg=key)
    assert int(result.state.evaluations) == CLI_DEFAULT["evaluations"]
