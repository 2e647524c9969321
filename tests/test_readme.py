"""The README's Python examples run as written."""

import pathlib
import re

import pytest
from test_api import SNIPPET  # tests/ is on sys.path (pytest prepends it)

README = (pathlib.Path(__file__).parent.parent / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, re.S)


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_example_runs(code, tmp_path, monkeypatch):
    if code == SNIPPET:
        pytest.skip("the grasp search: tests/test_api.py runs it and checks its grasp")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})


def test_the_readme_grasp_search_is_the_tested_one():
    """A README block that runs ``problem.search`` is tests/test_api.py's SNIPPET verbatim."""
    for code in BLOCKS:
        if "problem.search(" in code:
            assert code == SNIPPET
