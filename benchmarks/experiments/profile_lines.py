"""Where the compiled fitness's time and size go, by the jaxgrasp function (or line) behind them.

    python -m benchmarks.experiments.profile_lines [--hand shadow] [--object cylinder
        --radius 1 --height 3] [--batch 796] [--by function|line|file] [--top 30]

An untested investigation (see README.md here): it reads XLA's compiled HLO text (its
``FileNames``/``FunctionNames``/``FileLocations``/``StackFrames`` tables and each instruction's
``stack_frame_id``) and a ``jax.profiler`` trace, formats that XLA may change.

The CLI's problem of the given flags (``benchmarks.common.grasp_config``: ``--hand``,
``--object`` and its dimensions) is compiled as the search evaluates it (``jit(vmap)`` over a
population on the last axis, the search's fitness parameters) for ``--batch`` random genomes,
then traced for ``--repeats`` calls.  Two tables:

* **time**: the operations' own time from the trace (on a CPU each fusion is one event; events
  of the two threads add up, so the total is CPU time, more than the wall time of a call),
  each event's time split over the jaxgrasp functions of the instructions inside it in
  proportion to their count (a fusion mixes instructions of several functions; the split is
  an estimate);
* **size**: the instructions of the compiled program per jaxgrasp function, the program size
  that compile time grows with.

A function is the innermost jaxgrasp frame of an instruction's stack; instructions with none
(parameters, constants, layout copies) count as ``(no frame)``.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common


def _section(hlo: str, name: str) -> str:
    parts = hlo.split("\n" + name + "\n", 1)
    return parts[1].split("\n\n", 1)[0] if len(parts) == 2 else ""


def frame_names(hlo: str, by: str) -> dict[str, str]:
    """``stack_frame_id -> label`` of the innermost ``jaxgrasp/`` frame of each stack
    (``by``: ``"function"`` ``file.py:function``, ``"line"`` ``file.py:line``, ``"file"``)."""
    files = dict(re.findall(r'^(\d+) "([^"]*)"', _section(hlo, "FileNames"), re.M))
    funcs = dict(re.findall(r'^(\d+) "([^"]*)"', _section(hlo, "FunctionNames"), re.M))
    locs = {k: (f, fn, line) for k, f, fn, line in re.findall(
        r"^(\d+) \{file_name_id=(\d+) function_name_id=(\d+) line=(\d+)",
        _section(hlo, "FileLocations"), re.M)}
    frames = {k: (loc, parent) for k, loc, parent in re.findall(
        r"^(\d+) \{file_location_id=(\d+) parent_frame_id=(\d+)",
        _section(hlo, "StackFrames"), re.M)}
    out = {}
    for fid in frames:
        cur, label = fid, "(no jaxgrasp frame)"
        for _ in range(100):
            loc, parent = frames[cur]
            f, fn, line = locs[loc]
            path = files.get(f, "")
            if "/jaxgrasp/" in path:
                base = os.path.basename(path)
                label = {"file": base, "line": f"{base}:{line}"}.get(
                    by, f"{base}:{funcs.get(fn, '?')}")
                break
            if parent == cur or parent not in frames:
                break
            cur = parent
        out[fid] = label
    return out


def instruction_frames(hlo: str) -> tuple[dict, dict]:
    """``(fused, own)``: ``fused`` maps each fusion to the frame ids of the instructions of
    the computation it calls, ``own`` each instruction with a frame to ``[its frame id]``."""
    calls = dict(re.findall(r"^\s*(?:ROOT )?%([\w.\-]+) = [^\n]*? calls=%([\w.\-]+)", hlo, re.M))
    bodies = {m.group(1): re.findall(r"stack_frame_id=(\d+)", m.group(2))
              for m in re.finditer(r"^%?([\w.\-]+) [^\n]*\{\n(.*?)\n\}", hlo, re.M | re.S)}
    own = {n: [i] for n, i in re.findall(
        r"^\s*(?:ROOT )?%([\w.\-]+) = [^\n]*stack_frame_id=(\d+)", hlo, re.M)}
    return {n: bodies.get(c, []) for n, c in calls.items()}, own


def _op_events(trace_dir: str, repeats: int) -> collections.Counter:
    """Microseconds per call of every operation event (no Python, runtime or wrapper
    events) in the trace under ``trace_dir``."""
    path = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True)[0]
    with gzip.open(path) as f:
        events = json.load(f)["traceEvents"]
    skip = ("$", "Thunk", "Pjit", "Execute", "PjRt")
    out = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not any(s in e["name"] for s in skip):
            out[e["name"]] += e["dur"] / repeats
    return out


def profile(flags: dict, batch: int, repeats: int, by: str, seed: int = 0) -> dict:
    """The two tables (``label -> microseconds per call`` and ``label -> instructions``) of
    the CLI's problem of ``flags``, with the total op time and the compiled program's size."""
    cfg = common.grasp_config(**flags)
    _, problem, obj, _ = common.grasp_setup(cfg)
    lo, hi = np.asarray(problem.lower), np.asarray(problem.upper)
    q = lo + np.random.default_rng(seed).random((batch, *lo.shape)) * (hi - lo)
    q = jnp.moveaxis(jnp.asarray(q.astype(np.float32)), 0, -1)  # as the search evaluates it
    params = problem.params_for()
    fn = jax.jit(lambda x, o: jax.vmap(lambda g, b: problem.fitness(g, b, params=params),
                                       in_axes=(-1, None))(x, o))
    compiled = fn.lower(q, obj).compile()
    hlo = compiled.as_text()
    names = frame_names(hlo, by)
    fused, own = instruction_frames(hlo)
    size = collections.Counter(names.get(i, "(no frame)")
                               for i in re.findall(r"stack_frame_id=(\d+)", hlo))
    call = lambda: jax.block_until_ready(compiled(q, obj))  # noqa: E731
    for _ in range(3):
        call()
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(repeats):
                call()
        events = _op_events(d, repeats)
    time_us = collections.Counter()
    for name, us in events.items():
        ids = fused.get(name) or own.get(name) or []
        if not ids:
            time_us["(no frame) " + re.sub(r"\.\d+$", "", name)] += us
            continue
        counts = collections.Counter(names.get(i, "(no frame)") for i in ids)
        n = sum(counts.values())
        for label, k in counts.items():
            time_us[label] += us * k / n
    return {"hand": problem.hand.info.name, "object": obj.geometry().label, "batch": batch,
            "op_us_per_call": sum(events.values()), "instructions": sum(size.values()),
            "time_us": dict(time_us.most_common()), "size": dict(size.most_common())}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.experiments.profile_lines",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--hand", default="salisbury", help="salisbury, shadow or an MJCF path")
    ap.add_argument("--object", default="box",
                    help="box, sphere, cylinder, capsule, ellipsoid or mesh")
    ap.add_argument("--radius", type=float, help="the object's radius, in")
    ap.add_argument("--height", type=float, help="the object's height, in")
    ap.add_argument("--size", type=float, nargs=3, help="box size or ellipsoid radii, in")
    ap.add_argument("--mesh", help="the mesh file (metres)")
    ap.add_argument("--batch", type=int, default=796, help="genomes per call (a generation's)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--by", choices=("function", "line", "file"), default="function")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    flags = {"hand": args.hand, "object": args.object}
    flags.update({k: v for k, v in (("radius", args.radius), ("height", args.height),
                                    ("size", args.size), ("mesh", args.mesh)) if v is not None})
    if flags["object"] == "box":
        del flags["object"]
    res = profile(flags, args.batch, args.repeats, args.by)
    print(f"{res['hand']} on {res['object']}, batch {res['batch']}: "
          f"{res['op_us_per_call']:.0f} us of op time per call, "
          f"{res['instructions']} instructions")
    total_t, total_n = res["op_us_per_call"], res["instructions"]
    rows = list(res["time_us"].items())[:args.top]
    print(f"\n{'time':>9} {'share':>6}  {args.by}")
    for label, us in rows:
        print(f"{us:7.0f}us {us / total_t:6.1%}  {label}")
    print(f"\n{'instrs':>9} {'share':>6}  {args.by}")
    for label, n in list(res["size"].items())[:args.top]:
        print(f"{n:9d} {n / total_n:6.1%}  {label}")
    if args.json:
        common.write_json(args.json, {"machine": common.machine_info(), **res})
    return res


if __name__ == "__main__":
    main()
