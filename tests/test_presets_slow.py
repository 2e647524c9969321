"""Full-length checks of the presets (marked slow: run with pytest --runslow)."""

import jax
import numpy as np
import pytest

from jaxgrasp import fitness
from jaxgrasp.config import PRESETS, build, resolve
from jaxgrasp.evolve import run_batch


@pytest.mark.slow
@pytest.mark.parametrize("preset", list(PRESETS))
def test_preset_best_grasps_are_feasible_and_touch(preset):
    """The paper's protocol (400 x 5000) over 4 seeds: every best grasp is feasible and every
    virtual sphere touches the object."""
    cfg = resolve(flags=dict(preset=preset))
    problem, box, search = build(cfg)
    keys = jax.vmap(jax.random.key)(np.arange(4))
    res = run_batch(search, keys, box, num_generations=cfg.generations, in_axes=None)
    assert np.all(np.asarray(res.best_feasible))
    touch = jax.vmap(lambda q: fitness.all_spheres_touch(problem.context(q, box)))(
        res.best_genome)
    assert np.all(np.asarray(touch))


@pytest.mark.gpu
def test_search_runs_on_the_gpu():
    cfg = resolve(flags=dict(search=dict(generations=200)))
    problem, box, search = build(cfg)
    res = search.run(jax.random.key(0), 200, box)
    assert res.best_fitness.devices().pop().platform == "gpu"
    assert bool(res.best_feasible)
