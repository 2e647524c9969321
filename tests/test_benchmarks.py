"""The benchmarks' shared helpers, and the smallest settings of compile_time and physics_batch
(throughput, quality and restarts_needed: test_baselines.py, test_quality_bench.py,
test_restarts_needed.py)."""

import json
import math

import numpy as np
import pytest

from benchmarks import common


@pytest.mark.parametrize("kind, short", [
    ("NVIDIA H100 80GB HBM3", "h100"), ("NVIDIA H200", "h200"), ("NVIDIA A100-SXM4-40GB", "a100"),
    ("Tesla V100-SXM2-16GB", "v100"), ("NVIDIA GeForce RTX 4090", "rtx4090"), ("TPU v4", "tpuv4"),
    ("NVIDIA L4", "l4"),
])
def test_short_device_names(kind, short):
    assert common.short_device_name(kind) == short


def test_result_paths_and_json(tmp_path, monkeypatch):
    import jax

    monkeypatch.setattr(common, "RESULTS_DIR", str(tmp_path / "results"))
    if jax.default_backend() == "cpu":
        assert common.device_name() == "cpu"
    assert common.result_path("throughput").endswith(
        f"/results/throughput_{common.device_name()}.json")
    assert common.result_path("quality", "hold", "r4", device="h100").endswith(
        "/results/quality-hold-r4_h100.json")
    assert common.result_path("throughput", "", device="h200").endswith("/throughput_h200.json")
    path = common.result_path("x")
    doc = {"a": (1, np.float32(2.5)), "b": math.nan, "c": np.arange(2), "d": np.bool_(True)}
    common.write_json(path, doc)
    assert json.loads(open(path).read()) == {"a": [1, 2.5], "b": None, "c": [0, 1], "d": True}
    common.write_json(path, {"a": 1})  # overwritten by the next run
    assert json.loads(open(path).read()) == {"a": 1}


def test_compile_time_smallest_setting(tmp_path):
    from benchmarks import compile_time

    out = tmp_path / "c.json"
    result = compile_time.main(["--generations", "1", "--programs", "fitness,run",
                                "--json", str(out)])
    assert set(result["cases"]) == {"fitness", "run"}
    doc = json.loads(out.read_text())
    assert doc["cases"]["fitness"]["per_fitness"] == 1.0
    assert doc["cases"]["run"]["total_s"] > 0 and doc["versions"]["jax"]
    with pytest.raises(SystemExit):
        compile_time.main(["--programs", "nope"])


def test_physics_batch_smallest_setting(tmp_path):
    from benchmarks import physics_batch

    out = tmp_path / "p.json"
    result = physics_batch.main(["--grasps", "2", "--processes", "1", "--skip-mjx",
                                 "--json", str(out)])
    assert result["cpu"]["grasps"] == 2 and 0 <= result["cpu"]["held"] <= 2
    assert json.loads(out.read_text())["cpu"]["pool_grasps_per_s"] > 0


@pytest.mark.slow
def test_physics_batch_mjx_smallest_setting(tmp_path):
    from benchmarks import physics_batch

    result = physics_batch.main(["--grasps", "2", "--skip-cpu", "--mjx-batch", "2",
                                 "--mjx-steps", "2", "--json", str(tmp_path / "p.json")])
    assert result["mjx"]["batch"] == 2 and result["mjx"]["projected_grasps_per_s"] > 0


def test_fitness_cases_smallest_setting(tmp_path):
    """``benchmarks.fitness_cases`` at its smallest: every row's rates and paired ratios, the
    whole search per evaluation, and the JSON it writes."""
    from benchmarks import fitness_cases

    out = tmp_path / "fc.json"
    fitness_cases.main(["--population", "64", "--repeats", "2", "--hands", "salisbury",
                        "--objects", "box", "sphere", "--search-generations", "2",
                        "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["case"] for r in rows] == ["salisbury/box", "salisbury/sphere"]
    box, sphere = rows
    assert box["time_ratio_vs_first"] == box["time_ratio_vs_hand_box"] == 1.0
    assert box["search_ratio_vs_first"] == 1.0
    assert sphere["time_ratio_vs_first"] > 0 and sphere["time_ratio_vs_hand_box"] > 0
    for r in rows:
        assert r["evals_per_s"] > 0 and r["feasible_fraction"] >= 0
        # the initial population, then two offspring sets a generation
        assert r["search_evaluations"] > 2 * r["search_population"]
        assert r["search_evals_per_s"] > 0


def test_candidates_smallest_setting(tmp_path):
    """``benchmarks.candidates`` at its smallest: per search the candidates, those that hold
    and the reported best's verdict agree with the candidate records it writes; the pooled
    summary over two searches (``--table`` of the run with a second, made-up search added)."""
    from benchmarks import candidates

    out = tmp_path / "c.json"
    # one seed: a second one runs the same code again (and traces the whole search again)
    assert candidates.main(["--presets", "small", "--random-boxes", "0", "--seeds", "1",
                            "--objective", "paper", "--weights", "epsilon=2",
                            "--model-kp", "3", "--generations", "2", "--population", "24",
                            "--candidates", "3", "--processes", "1", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["complete"] and [r["seed"] for r in doc["runs"]] == [0]
    assert doc["settings"]["weights"] == {"epsilon": 2.0} and doc["settings"]["model_kp"] == 3
    cfg = candidates._config("paper", doc["cases"][0], doc["settings"])  # what each search ran
    assert cfg.weights == {"epsilon": 2.0} and cfg.objective == "paper"
    for r in doc["runs"]:
        holds = [c["holds"] for c in r["records"]]
        assert 1 <= r["candidates"] == len(holds) <= 3  # grasps that touch
        assert all(any(c["touching"]) for c in r["records"])
        assert r["holding"] == sum(holds) and r["best_holds"] == any(holds)
        assert r["top_holds"] == holds[0]
        assert r["search_s"] > 0 and r["physics_s"] > 0
    pooled = doc["summary"]["pooled"]
    assert pooled["searches"] == 1 and pooled["best_holds"] == doc["runs"][0]["best_holds"]
    # --table: the same tables again from the stored records
    stored = out.read_text()
    assert candidates.main(["--table", str(out)]) == 0
    assert json.loads(out.read_text()) == json.loads(stored)
    assert candidates.main(["--table", str(tmp_path / "none.json")]) == 2
    # --table pools two searches: the stored one and a copy of it (seed 1) whose first
    # candidate's verdict is flipped
    two = json.loads(stored)
    other = json.loads(json.dumps(two["runs"][0]))
    first = other["records"][0]
    first["holds"] = not first["holds"]
    first["physics"]["max_penetration_mm"] = 0.0
    holds = [c["holds"] for c in other["records"]]
    other.update(seed=1, holding=sum(holds), best_holds=any(holds), top_holds=holds[0])
    two["runs"].append(other)
    pair = tmp_path / "two.json"
    pair.write_text(json.dumps(two))
    assert candidates.main(["--table", str(pair)]) == 0
    runs = json.loads(pair.read_text())["runs"]
    both = json.loads(pair.read_text())["summary"]["pooled"]
    assert both["searches"] == 2 and both["candidates"] == 2 * doc["runs"][0]["candidates"]
    assert both["best_holds"] == sum(r["best_holds"] for r in runs) / 2
    assert both["top_holds"] == sum(r["top_holds"] for r in runs) / 2 == 0.5
    assert both["holding_mean"] == sum(r["holding"] for r in runs) / 2
    clean = [[c["holds"] and c["physics"]["max_penetration_mm"] < 1.0 for c in r["records"]]
             for r in runs]
    assert both["best_holds_clean"] == sum(any(c) for c in clean) / 2
    assert both["holding_clean_mean"] == sum(map(sum, clean)) / 2
    # --revalidate: the stored grasps hold-tested again; unchanged settings, the same verdicts
    again = tmp_path / "again.json"
    assert candidates.main(["--revalidate", str(out), "--processes", "1",
                            "--json", str(again)]) == 0
    redone = json.loads(again.read_text())
    assert [[c["holds"] for c in r["records"]] for r in redone["runs"]] == [
        [c["holds"] for c in r["records"]] for r in doc["runs"]]
    assert redone["summary"]["pooled"]["best_holds"] == pooled["best_holds"]
    shallow = tmp_path / "shallow.json"
    assert candidates.main(["--revalidate", str(out), "--squeeze-depth", "0", "--friction",
                            "0.4", "--processes", "1", "--json", str(shallow)]) == 0
    redone = json.loads(shallow.read_text())
    assert redone["settings"]["physics"] == {"squeeze_depth": 0.0, "friction": 0.4}
    assert redone["settings"]["model_kp"] == 3 and redone["revalidated_from"] == str(out)
    for old, new in zip(doc["runs"], redone["runs"], strict=True):
        assert [c["joint_angles"] for c in new["records"]] == [
            c["joint_angles"] for c in old["records"]]
        assert new["holding"] == sum(c["holds"] for c in new["records"])
        for c in new["records"]:
            assert c["holds"] == c["physics"]["success"] == (not c["physics"]["failed"])
    assert "fingertips touching" in redone["touching_markdown"]
    balanced = tmp_path / "balanced.json"
    assert candidates.main(["--revalidate", str(out), "--squeeze", "balanced",
                            "--squeeze-force", "8", "--squeeze-friction", "0.4",
                            "--processes", "1", "--json", str(balanced)]) == 0
    redone = json.loads(balanced.read_text())
    assert redone["settings"]["physics"] == {"squeeze": "balanced", "squeeze_force": 8.0,
                                             "squeeze_friction": 0.4}
    assert all(c["physics"]["squeeze_kind"] in ("depth", "balanced")
               for r in redone["runs"] for c in r["records"])
    for bad in (["--json", str(tmp_path / "x.json")], ["--squeeze-depth", "-1"],
                ["--friction", "0"], ["--pregrasp-distance", "nan"], ["--squeeze-force", "0"],
                ["--squeeze-friction", "-0.1"]):
        target = [] if "--json" in bad else ["--json", str(tmp_path / "x.json")]
        args = ["--revalidate", str(out if "--json" not in bad else tmp_path / "none.json")]
        assert candidates.main([*args, *bad, *target]) == 2
    assert candidates.main(["--revalidate", str(out)]) == 2  # no --json
    assert not (tmp_path / "x.json").exists()
    assert candidates.main(["--candidates", "0", "--json", str(out)]) == 2
    for kp in ("0", "-2", "nan"):
        assert candidates.main(["--model-kp", kp, "--json", str(tmp_path / "bad.json")]) == 2
    for bad in ("epsilon", "epsilon=x", "nope=1"):
        assert candidates.main(["--presets", "small", "--random-boxes", "0", "--seeds", "1",
                                "--weights", bad, "--json", str(tmp_path / "bad.json")]) == 2
