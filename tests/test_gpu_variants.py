"""benchmarks/gpu_variants.py: the kernel table of a profiler trace, and the variant names."""

import gzip
import json

import pytest

from benchmarks import gpu_variants as gv


def test_kernel_table_counts_device_kernels_per_generation(tmp_path):
    events = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
        {"ph": "M", "name": "process_name", "pid": 7, "args": {"name": "/device:GPU:0"}},
        {"ph": "X", "pid": 1, "name": "host_op", "ts": 0, "dur": 99.0},  # not a kernel
    ]
    for g in range(4):  # 4 generations: fitness once, compaction twice each
        events.append({"ph": "X", "pid": 7, "name": "fitness", "ts": 10 * g, "dur": 4.0})
        events += [{"ph": "X", "pid": 7, "name": "refill", "ts": 10 * g + 5, "dur": 1.5}] * 2
    run = tmp_path / "plugins" / "profile" / "run1"
    run.mkdir(parents=True)
    with gzip.open(run / "host.perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": events}, f)
    table = gv.kernel_table(str(tmp_path), generations=4)
    assert table["kernels_per_gen"] == 3
    assert table["device_us_per_gen"] == pytest.approx(7.0)
    assert [r["kernel"] for r in table["rows"]] == ["fitness", "refill"]
    assert table["rows"][1] == {"kernel": "refill", "calls_per_gen": 2.0, "us_per_gen": 3.0}
    assert "error" in gv.kernel_table(str(tmp_path / "none"), generations=4)


def test_unknown_variant_is_refused():
    with pytest.raises(SystemExit, match="unknown variant"):
        gv._apply("fastest")
    assert gv._apply("unroll=8") == 8
