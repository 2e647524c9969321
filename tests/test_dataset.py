"""python -m jaxgrasp.dataset: bad input, a small data set, resuming, and the same files from a
local Ray cluster, also when a worker is killed mid-task."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxgrasp import dataset

TINY = ["--population", "16", "--generations", "4", "--restarts", "1", "--grasps", "2",
        "--no-progress", "--processes", "1"]


def _box_mesh(path, size):
    """A box as an OBJ file (metres)."""
    hx, hy, hz = (s / 2 for s in size)
    v = [(x, y, z) for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = [f"v {x} {y} {z}" for x, y, z in v]
    for a, b, c, d in quads:
        lines += [f"f {a + 1} {b + 1} {c + 1}", f"f {a + 1} {c + 1} {d + 1}"]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def objects(tmp_path_factory):
    folder = tmp_path_factory.mktemp("objects")
    for i in range(2):  # one shape (one compiled search), two names (two seeds)
        _box_mesh(folder / f"box{i}.obj", (0.03, 0.03, 0.05))
    return folder


def _files(out):
    return {f: (out / f).read_bytes() for f in sorted(os.listdir(out)) if f.endswith(".json")}


@pytest.fixture(scope="module")
def local_run(objects, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    assert dataset.main(["--objects", str(objects), "--out", str(out), *TINY]) == 0
    return out


def test_bad_input_is_one_line(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    for args, message in [(["--objects", str(empty)], "no objects"),
                          (["--objects", str(tmp_path / "nope")], "no such folder"),
                          (["--objects", str(empty), "--grasps", "0"], "--grasps must be >= 1")]:
        assert dataset.main([*args, "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err


def test_without_ray_the_flag_names_the_extra(objects, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    assert dataset.main(["--objects", str(objects), "--out", str(tmp_path), "--ray",
                         *TINY]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["jaxgrasp.dataset: error: --ray needs ray: pip install 'jaxgrasp[ray]'"]


def test_a_small_data_set(local_run):
    files = _files(local_run)
    assert sorted(files) == ["box0.json", "box1.json"]
    for name, text in files.items():
        r = json.loads(text)
        assert r["object"] == name[:-5] and r["candidates"] == len(r["grasps"]) <= 2
        for g in r["grasps"]:
            assert any(g["touching"])  # only grasps that touch the object
            assert isinstance(g["holds"], bool) and "directions" in g["physics"]
            assert len(g["wrist"]["position"]) == 3
    assert sum(json.loads(t)["candidates"] for t in files.values()) >= 1
    rows = (local_run / "summary.csv").read_text().splitlines()
    assert rows[0] == ",".join(dataset.SUMMARY_FIELDS) and len(rows) == 3


def test_seeds_come_from_the_object_not_the_order(objects, local_run, tmp_path):
    """One object alone (a manifest of it) gives the same file as in the whole run."""
    manifest = tmp_path / "one.json"
    manifest.write_text(json.dumps({"objects": [{"name": "box1",
                                                 "file": str(objects / "box1.obj")}]}))
    out = tmp_path / "out"
    assert dataset.main(["--objects", str(manifest), "--out", str(out), *TINY]) == 0
    assert (out / "box1.json").read_bytes() == (local_run / "box1.json").read_bytes()


def test_a_rerun_skips_finished_objects(objects, local_run, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "box0.json").write_bytes((local_run / "box0.json").read_bytes())
    assert dataset.main(["--objects", str(objects), "--out", str(out), *TINY]) == 0
    err = capsys.readouterr().err
    assert "box0" not in err and "box1" in err
    assert _files(out) == _files(local_run)


def test_a_pool_tests_one_object_while_the_next_is_searched(objects, local_run, tmp_path,
                                                            monkeypatch):
    """With a pool of hold-test processes the files are those of the one-process run, and the
    first object's hold tests were handed to the pool before the second object's search."""
    order = []
    from jaxgrasp import physics

    search, submit = dataset.search_object, physics.validate_async

    def searched(args, name, path):
        order.append(("search", name))
        return search(args, name, path)

    def submitted(grasps, pool, config=None):
        order.append(("tests", len(grasps)))
        return submit(grasps, pool, config)

    monkeypatch.setattr(dataset, "search_object", searched)
    monkeypatch.setattr(physics, "validate_async", submitted)
    out = tmp_path / "out"
    argv = ["--objects", str(objects), "--out", str(out), *TINY[:-1], "2"]
    assert dataset.main(argv) == 0
    assert _files(out) == _files(local_run)
    assert [o[0] for o in order] == ["search", "tests", "search", "tests"]


def test_ctrl_c_in_a_search_keeps_the_object_whose_tests_run(objects, local_run, tmp_path,
                                                             monkeypatch, capsys):
    """Ctrl-C while the second object is searched: the first object's hold tests finish and
    its file is written; exit 130, and the same command finishes the rest."""
    search = dataset.search_object
    calls = []

    def interrupted(args, name, path):
        calls.append(name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return search(args, name, path)

    monkeypatch.setattr(dataset, "search_object", interrupted)
    out = tmp_path / "out"
    argv = ["--objects", str(objects), "--out", str(out), *TINY[:-1], "2"]
    assert dataset.main(argv) == 130
    assert "interrupted; 1/2 objects done" in capsys.readouterr().err
    assert _files(out) == {"box0.json": _files(local_run)["box0.json"]}
    monkeypatch.setattr(dataset, "search_object", search)
    assert dataset.main(argv) == 0
    assert _files(out) == _files(local_run)


def test_ray_gives_the_same_files_when_a_worker_is_killed(objects, local_run, tmp_path):
    """A local Ray cluster writes the one-machine run's files, also when one of its workers
    is killed mid-task (the task runs again elsewhere)."""
    pytest.importorskip("ray")
    out, log = tmp_path / "ray", tmp_path / "log"
    env = dict(os.environ, JAXGRASP_DATASET_TASK_LOG=str(log),
               PYTHONPATH=os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "jaxgrasp.dataset", "--objects",
                             str(objects), "--out", str(out), "--ray", "--ray-cpus", "2",
                             *TINY], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    killed, deadline = None, time.time() + 300
    while killed is None and time.time() < deadline and proc.poll() is None:
        starts = sorted(log.iterdir()) if log.exists() else []
        if starts:
            name, pid = starts[0].name.rsplit(".", 1)
            time.sleep(1.0)  # mid-task: importing, compiling or searching
            os.kill(int(pid), signal.SIGKILL)
            killed = name
        time.sleep(0.2)
    stdout, stderr = proc.communicate(timeout=600)
    assert killed and proc.returncode == 0, stderr.decode()[-2000:]
    assert _files(out) == _files(local_run)
    starts = [f.name.rsplit(".", 1)[0] for f in log.iterdir()]
    assert starts.count(killed) >= 2  # it ran again elsewhere
    assert np.all([n.startswith("box") for n in starts])


@pytest.mark.slow  # a third Ray cluster and a resumed run: minutes on 2 cores
def test_ray_ctrl_c_then_the_same_command_finishes(objects, local_run, tmp_path):
    """Ctrl-C (SIGINT) of a Ray run keeps every finished object's file, exits 130, and the same
    command run again finishes the rest: the files equal the one-machine run's."""
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    argv = ["--objects", str(objects), "--out", str(out), "--ray", "--ray-cpus", "2", *TINY]
    env = dict(os.environ,
               PYTHONPATH=os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "jaxgrasp.dataset", *argv], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not list(out.glob("*.json")):
        time.sleep(0.2)
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=300)
    done = _files(out)
    if proc.returncode == 130:  # interrupted with objects left: they are redone below
        assert "interrupted" in stderr.decode() and len(done) < 2
    else:  # every object was done before the signal arrived
        assert proc.returncode == 0, stderr.decode()[-2000:]
    assert all(done[f] == _files(local_run)[f] for f in done)  # no half-written file
    assert dataset.main(argv) == 0
    assert _files(out) == _files(local_run)
