"""The hold test's squeeze as a run setting: --squeeze, [search] squeeze, result.json."""

from __future__ import annotations

import json

import pytest

from jaxgrasp import config
from jaxgrasp.config import ConfigError


def test_squeeze_setting_resolves_and_is_written_only_when_not_the_default(tmp_path):
    cfg = config.resolve()
    assert cfg.squeeze == "depth" and "squeeze" not in cfg.search_table()
    toml = tmp_path / "run.toml"
    toml.write_text('[search]\nsqueeze = "balanced"\n')
    cfg = config.resolve(toml=config.load_toml(toml))
    assert cfg.squeeze == "balanced" and cfg.search_table()["squeeze"] == "balanced"
    assert config.RunConfig.from_dict(cfg.to_dict()) == cfg
    physics = pytest.importorskip("jaxgrasp.physics")
    assert config.SQUEEZES == physics.SQUEEZES
    assert cfg.hold_test().squeeze == "balanced"
    with pytest.raises(ConfigError, match="squeeze"):
        config.resolve(flags={"search": {"squeeze": "hard"}})


def test_run_cli_hold_tests_with_the_balanced_squeeze(tmp_path, capsys):
    pytest.importorskip("mujoco")
    from jaxgrasp import run as cli

    out = tmp_path / "out"
    assert cli.main(["--preset", "small", "--population", "16", "--generations", "4",
                     "--chunk", "4", "--no-progress", "--no-plots", "--squeeze", "balanced",
                     "--validate", "--out", str(out)]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["search"]["squeeze"] == "balanced"
    assert r["validation"]["config"]["squeeze"] == "balanced"
    assert r["validation"]["squeeze_kind"] in ("depth", "balanced")
    assert cli.main(["--squeeze", "hard", "--generations", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "squeeze" in err[0]
