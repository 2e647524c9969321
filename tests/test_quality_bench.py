"""benchmarks/quality.py: the random-box generator, the table, and a tiny end-to-end run."""

import json

import numpy as np
import pytest

from benchmarks import quality


def test_random_boxes_deterministic_and_in_range():
    from jaxgrasp.config import euler_to_matrix
    from jaxgrasp.objects import Box

    a, b = quality.random_boxes(20), quality.random_boxes(20)
    assert a == b
    assert quality.random_boxes(5) == a[:5]
    assert quality.random_boxes(5, seed=1) != a[:5]
    assert len({c["name"] for c in a}) == 20
    for c in a:
        size, pos = np.array(c["size"]), np.array(c["position"])
        rot = euler_to_matrix(c["euler"])
        assert np.all((size >= 0.75) & (size <= 3.0))
        assert np.all(np.abs(pos[:2]) <= 0.3)
        assert 2.0 <= pos[2] <= 3.5
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        lowest = (pos + (corners * size / 2) @ rot.T)[:, 2].min()
        assert lowest >= 0.5 - 1e-3  # (rounding of the stored numbers)
        Box(size=size, position=pos, rotation=rot)  # valid


def test_table_summary_and_verdict():
    g = lambda ok, q1: dict(feasible=True, all_touch=ok, force_closure=ok, q1=q1,
                            physics_success=ok, wall_per_search_s=0.5)
    s = quality.summarize([g(True, 0.1), g(True, 0.3), g(False, None), g(True, -0.2)])
    assert s["n"] == 4 and s["physics_success"] == 0.75 and s["physics_successes"] == 3
    assert s["mean_q1"] == pytest.approx(0.2 / 3)
    lo, hi = s["physics_ci95"]
    assert 0 < lo < 0.75 < hi < 1
    text = quality.format_table([quality.table_row("paper", "small", s)])
    lines = text.splitlines()
    assert len(lines) == 3 and lines[0].startswith("| objective") and "physics success %" in text
    cells = [c.strip() for c in lines[2].strip("|").split("|")]
    assert cells[:3] == ["paper", "small", "4"] and cells[7] == "75" and cells[6] == "0.0667"
    assert len({len(line) for line in lines}) == 1  # aligned
    empty = quality.summarize([])
    assert empty["n"] == 0 and "—" in quality.table_row("paper", "x", empty)[3]
    hi_s = dict(s, physics_success=0.95)
    text, t = quality.target_verdict({"paper": s, "paper+epsilon": hi_s})
    assert t["met"] and t["best_objective"] == "paper+epsilon" and "MET" in text
    assert "plain fitness gets 75 %" in text
    text, t = quality.target_verdict({"paper": s})
    assert not t["met"] and "NOT MET" in text


def test_quick_run_json(tmp_path, capsys):
    """One small end-to-end run (2 restarts, 2 seeds, a preset and a random box): the table,
    the JSON, and each grasp the best of its restarts, all from ONE batched call."""
    out = tmp_path / "q.json"
    rc = quality.main(["--quick", "--restarts", "2", "--seeds", "2", "--random-boxes", "1",
                       "--generations", "10", "--population", "16", "--processes", "1",
                       "--objectives", "paper", "--presets", "small", "--squeeze", "balanced",
                       "--json", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "restarts 2" in printed.splitlines()[0]
    assert "| paper" in printed and "target (>=" in printed
    doc = json.loads(out.read_text())
    for key in ("machine", "versions", "settings", "started_utc", "finished_utc", "cases",
                "target", "summary", "grasps", "runs", "table_markdown"):
        assert key in doc
    assert doc["settings"]["generations"] == 10 and doc["settings"]["population"] == 16
    assert doc["settings"]["restarts"] == 2 and doc["settings"]["squeeze"] == "balanced"
    assert [c["name"] for c in doc["cases"]] == ["small", "random-00"]
    assert doc["machine"]["cpu_count"] and doc["versions"]["jax"]
    call = doc["runs"]["paper"]["calls"][0]
    assert call["batch"] == 8 and call["grasps"] == 4 and call["restarts"] == 2  # ONE call
    assert call["wall_per_grasp_s"] == pytest.approx(2 * call["wall_per_search_s"])
    assert len(doc["grasps"]) == 4
    assert sorted((g["case"], g["seed"]) for g in doc["grasps"]) == [
        ("random-00", 0), ("random-00", 1), ("small", 0), ("small", 1)]
    for g in doc["grasps"]:
        assert g["objective"] == "paper"
        assert np.array(g["joint_angles"]).shape == (3, 3)
        assert isinstance(g["force_closure"], bool) and isinstance(g["physics_success"], bool)
        assert g["q1"] is None or -3 < g["q1"] < 3
        assert set(g["physics"]["directions"]) and "passed" in next(
            iter(g["physics"]["directions"].values()))
        assert g["physics"]["success"] == g["physics_success"]
        assert g["physics"]["squeeze_kind"] in ("depth", "balanced")
        fits = g["restart_search_fitness"]
        assert len(fits) == 2 and g["restart"] in (0, 1)
        assert g["search_fitness"] == fits[g["restart"]]
        if g["search_feasible"]:  # the winner is the better one (ties to the first)
            assert g["restart"] == int(np.argmax([-np.inf if v is None else v for v in fits]))
    pooled = doc["summary"]["pooled"]["paper"]
    assert pooled["n"] == 4 and 0 <= pooled["physics_success"] <= 1


def test_default_result_file_names():
    s = dict(restarts=1, quick=False)
    assert quality.result_settings(list(quality.DEFAULT_OBJECTIVES), s) == []
    assert quality.result_settings(["hold"], s) == ["hold"]
    assert quality.result_settings(["hold"], dict(restarts=4, quick=True)) == [
        "hold", "r4", "quick"]
    assert quality.result_settings([], dict(restarts=1, quick=False, squeeze="balanced")) == [
        "squeeze-balanced"]


def test_bad_arguments():
    assert quality.main(["--objectives", "nope"]) == 2
    assert quality.main(["--presets", "", "--random-boxes", "0"]) == 2
    assert quality.main(["--restarts", "0", "--quick"]) == 2
