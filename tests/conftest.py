"""Test options: slow checks run only with --runslow; GPU checks only where a GPU is present.

A test run shares one persistent XLA compilation cache (a temporary directory, unless JAX
already has one): the CLI tests build a new ``GeneticSearch`` (new ``jax.jit`` functions) per
run, and with the cache equal programs compile once. Under pytest-xdist (``-n``) the
controller makes the directory and its workers inherit it through ``JAXGRASP_TEST_XLA_CACHE``,
so a program compiled by one worker is read by the others.
"""

import os
import shutil
import tempfile

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
_CACHE_DIR = None


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", help="also run tests marked slow")


def pytest_configure(config):
    global _CACHE_DIR
    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    directory = os.environ.get("JAXGRASP_TEST_XLA_CACHE")
    if directory is None:  # the controller (or a run without xdist): make it, remove it after
        directory = _CACHE_DIR = tempfile.mkdtemp(prefix="jaxgrasp-test-xla-cache-")
        os.environ["JAXGRASP_TEST_XLA_CACHE"] = directory
    os.environ["JAXGRASP_CACHE_DIR"] = directory  # CLI child processes: this cache, not ~/.cache
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def pytest_unconfigure(config):
    if _CACHE_DIR:
        shutil.rmtree(_CACHE_DIR, ignore_errors=True)
        os.environ.pop("JAXGRASP_TEST_XLA_CACHE", None)
        os.environ.pop("JAXGRASP_CACHE_DIR", None)


# The longest files (XLA compilation, end-to-end runs), run first: under ``--dist loadfile``
# the two workers then end together instead of one of them starting test_run.py last.
LONGEST_FIRST = ("test_run.py", "test_dataset.py", "test_notebooks.py", "test_cli_models.py",
                 "test_candidates.py", "test_mjcf.py", "test_baselines.py", "test_evolve.py",
                 "test_fitness.py", "test_metrics.py", "test_problem.py", "test_benchmarks.py")


def pytest_collection_modifyitems(config, items):
    import jax

    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable

    has_gpu = any(d.platform == "gpu" for d in jax.devices())
    skip_slow = pytest.mark.skip(reason="slow: run with --runslow")
    skip_gpu = pytest.mark.skip(reason="needs a GPU")
    for item in items:
        if "slow" in item.keywords and not config.getoption("--runslow"):
            item.add_marker(skip_slow)
        if "gpu" in item.keywords and not has_gpu:
            item.add_marker(skip_gpu)


def shared_dir():
    """The project's shared assets folder (``$JAXGRASP_SHARED``, default ``/work/shared``,
    else ``<repository>/../shared``), or ``None`` when it is absent."""
    from pathlib import Path

    candidates = [Path(os.environ.get("JAXGRASP_SHARED", "/work/shared")),
                  Path(__file__).resolve().parents[1].parent / "shared"]
    return next((c for c in candidates if c.is_dir()), None)


@pytest.fixture
def shared_asset():
    """``shared_asset("hands/...")``: the path of a shared asset, or skip the test."""

    def get(relative: str):
        base = shared_dir()
        if base is None or not (base / relative).exists():
            pytest.skip(f"shared asset {relative} absent (set JAXGRASP_SHARED)")
        return base / relative

    return get


@pytest.fixture
def shared_objects():
    """``pathlib.Path`` of the shared test objects (``<shared>/objects``, see
    :func:`shared_dir`); the test is skipped when the folder is absent."""
    base = shared_dir()
    if base is None or not (base / "objects").is_dir():
        pytest.skip("shared objects absent (set JAXGRASP_SHARED)")
    return base / "objects"
