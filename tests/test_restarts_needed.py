"""benchmarks/restarts_needed.py: regrouping per-restart hold verdicts into K-restart runs."""

import json

import pytest

from benchmarks import restarts_needed as rn


def _doc():
    g = lambda case, seed, held, objective="hold": dict(
        objective=objective, case=case, seed=seed, restart_physics_success=held)
    return {"grasps": [
        g("a", 0, [True, False]), g("a", 1, [False, False]),
        g("a", 2, [False, False]), g("a", 3, [False, True]),
        g("b", 0, [False, False]), g("b", 1, [False, False]),
        g("b", 2, [False, False]), g("b", 3, [True, False]),
        g("b", 0, [True, True], objective="paper"),
    ]}


def test_regrouping_is_any_of_the_pooled_restarts():
    v = rn.restart_verdicts(_doc(), "hold")
    assert v["a"][3] == [False, True] and set(v) == {"a", "b"}
    one = rn.regrouped(v, 1)
    assert one["per_case"] == {"a": [True, False, False, True], "b": [False, False, False, True]}
    two = rn.regrouped(v, 2)  # seeds (0, 1) and (2, 3)
    assert two["per_case"] == {"a": [True, True], "b": [False, True]}
    assert (two["held"], two["n"]) == (3, 4)
    assert rn.regrouped(v, 3)["n"] == 2  # the fourth seed fills no group of 3


def test_table_rows_and_independence_estimate():
    res = rn.analyse(_doc(), "hold")
    assert res["restarts_in_run"] == 2 and res["seeds"] == 4
    assert res["per_restart_hold_rate"] == {"a": 0.25, "b": 0.125}
    by_k = {r["restarts"]: r for r in res["rows"]}
    assert set(by_k) == {2, 4, 8, 32}  # m = 1, 2, 4 seeds pooled, and the model-only 32
    assert (by_k[2]["held"], by_k[2]["n"]) == (3, 8) and by_k[2]["failing"] == ["a", "b"]
    assert (by_k[8]["held"], by_k[8]["n"]) == (2, 2) and by_k[8]["failing"] == []
    assert by_k[4]["estimate"] == pytest.approx((1 - 0.75 ** 4 + 1 - 0.875 ** 4) / 2)
    assert by_k[32]["n"] is None
    assert "| 4 | 2 | 3/4 | 75 |" in rn.format_table(res)


def test_cli(tmp_path, capsys):
    src, out = tmp_path / "q.json", tmp_path / "r.json"
    src.write_text(json.dumps(_doc()))
    assert rn.main([str(src), "--json", str(out)]) == 0
    assert "| restarts K" in capsys.readouterr().out
    assert json.loads(out.read_text())["rows"][0]["restarts"] == 2
    assert rn.main([str(src), "--objective", "nope"]) == 2
    assert "no grasps of objective" in capsys.readouterr().err
    assert rn.main([str(tmp_path / "missing.json")]) == 2


def test_result_file_is_named_after_the_input_device(tmp_path, monkeypatch):
    from benchmarks import common

    monkeypatch.setattr(common, "RESULTS_DIR", str(tmp_path))
    doc = dict(_doc(), machine={"jax_backend": "gpu", "gpu_name": "NVIDIA H100 80GB HBM3"})
    src = tmp_path / "q.json"
    src.write_text(json.dumps(doc))
    assert rn.main([str(src)]) == 0
    assert json.loads((tmp_path / "restarts-needed_h100.json").read_text())["rows"]
    src.write_text(json.dumps(_doc()))  # no machine: measured on a CPU
    assert rn.main([str(src), "--objective", "paper"]) == 0
    assert (tmp_path / "restarts-needed-paper_cpu.json").exists()
