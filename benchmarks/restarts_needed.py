"""How many restarts does ``--pick physics`` need? An analysis of a ``benchmarks.quality`` JSON.

``python -m benchmarks.restarts_needed RESULT.json [--objective hold] [--json FILE]``

A quality run with ``--restarts r`` hold-tests every restart of every (case, seed). The
restarts of different seeds of one case are independent searches from the same distribution
(only their keys differ), so pooling the restarts of ``m`` seeds gives ``m`` x ``r``-restart
runs exactly: with ``--pick physics`` a pooled group succeeds when any of its restarts holds.
For each ``K = m * r`` (``m`` dividing the number of seeds) this prints the share of groups
that hold, pooled over cases, with a 95 % Wilson interval, and next to it the estimate
``1 - (1 - p_c)^K`` from each case's per-restart hold rate ``p_c``, averaged over cases (the
independence model; it also covers K the data cannot be regrouped into).

Nothing here runs a search: every verdict comes from the input file, so the analysis is
reproducible from it. Results: ``benchmarks/results/restarts-needed[-OBJECTIVE]_<device>.json``
(the objective unless it is ``hold``; ``<device>`` the one the input was measured on; ``--json``
elsewhere), overwritten by the next analysis.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict

from benchmarks import common
from benchmarks.quality import wilson

DEFAULT_OBJECTIVE = "hold"


def restart_verdicts(doc: dict, objective: str) -> dict[str, dict[int, list[bool]]]:
    """``case -> seed -> [held per restart]`` of one objective (restart order kept)."""
    out: dict[str, dict[int, list[bool]]] = defaultdict(dict)
    for g in doc["grasps"]:
        if g["objective"] != objective:
            continue
        if "restart_physics_success" not in g:
            raise ValueError("the file has no per-restart hold verdicts (run benchmarks.quality "
                             "with --restarts >= 2)")
        out[g["case"]][int(g["seed"])] = [bool(v) for v in g["restart_physics_success"]]
    if not out:
        raise ValueError(f"no grasps of objective {objective!r} in the file")
    return dict(out)


def regrouped(verdicts: dict[str, dict[int, list[bool]]], seeds_per_group: int) -> dict:
    """Pool the restarts of ``seeds_per_group`` consecutive seeds of each case into one group;
    a group holds when any of its restarts does. Seeds that do not fill a group are left out.
    Returns ``{"held", "n", "per_case": {case: [held per group]}}``."""
    per_case = {}
    for case, by_seed in verdicts.items():
        seeds = sorted(by_seed)
        groups = [seeds[i:i + seeds_per_group]
                  for i in range(0, len(seeds) - seeds_per_group + 1, seeds_per_group)]
        per_case[case] = [any(any(by_seed[s]) for s in group) for group in groups]
    held = sum(sum(v) for v in per_case.values())
    n = sum(len(v) for v in per_case.values())
    return {"held": held, "n": n, "per_case": per_case}


def independence_estimate(verdicts: dict[str, dict[int, list[bool]]], k: int) -> float:
    """Mean over cases of ``1 - (1 - p_c)^k``, ``p_c`` the case's per-restart hold rate."""
    rates = []
    for by_seed in verdicts.values():
        flat = [v for seed in by_seed.values() for v in seed]
        rates.append(sum(flat) / len(flat))
    return sum(1.0 - (1.0 - p) ** k for p in rates) / len(rates)


def analyse(doc: dict, objective: str, extra_k=(32,)) -> dict:
    verdicts = restart_verdicts(doc, objective)
    r = len(next(iter(next(iter(verdicts.values())).values())))
    n_seeds = min(len(v) for v in verdicts.values())
    rows = []
    for m in range(1, n_seeds + 1):
        if n_seeds % m:
            continue
        g = regrouped(verdicts, m)
        lo, hi = wilson(g["held"], g["n"])
        rows.append(dict(restarts=m * r, seeds_pooled=m, held=g["held"], n=g["n"],
                         share=g["held"] / g["n"], ci95=(lo, hi),
                         estimate=independence_estimate(verdicts, m * r),
                         failing=sorted(c for c, v in g["per_case"].items() if not all(v))))
    for k in extra_k:
        if all(row["restarts"] != k for row in rows):
            rows.append(dict(restarts=k, seeds_pooled=None, held=None, n=None, share=None,
                             ci95=None, estimate=independence_estimate(verdicts, k),
                             failing=None))
    per_restart = {c: sum(sum(s) for s in v.values()) / sum(len(s) for s in v.values())
                   for c, v in verdicts.items()}
    return dict(objective=objective, restarts_in_run=r, seeds=n_seeds, rows=rows,
                per_restart_hold_rate=per_restart)


def format_table(result: dict) -> str:
    lines = ["| restarts K | seeds pooled | held (groups) | share % | 95 % CI | "
             "independence estimate % | cases not always held |",
             "|--:|--:|--:|--:|--:|--:|:--|"]
    for row in result["rows"]:
        if row["n"] is None:
            lines.append(f"| {row['restarts']} | — | — | — | — | "
                         f"{100 * row['estimate']:.0f} | — |")
            continue
        lo, hi = row["ci95"]
        lines.append(f"| {row['restarts']} | {row['seeds_pooled']} | {row['held']}/{row['n']} | "
                     f"{100 * row['share']:.0f} | {100 * lo:.0f}–{100 * hi:.0f} | "
                     f"{100 * row['estimate']:.0f} | {', '.join(row['failing']) or '—'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.restarts_needed",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("result", help="a benchmarks.quality JSON written with --restarts >= 2")
    p.add_argument("--objective", default=DEFAULT_OBJECTIVE,
                   help=f"objective to analyse (default {DEFAULT_OBJECTIVE})")
    p.add_argument("--json", metavar="FILE",
                   help="write the table's numbers here (default: see the module docstring)")
    args = p.parse_args(argv)
    try:
        with open(args.result) as f:
            doc = json.load(f)
        result = analyse(doc, args.objective)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {args.result}: {e}", file=sys.stderr)
        return 2
    result["source"] = args.result
    print(f"{args.objective}: {result['seeds']} seeds x {result['restarts_in_run']} restarts "
          f"per case, {len(result['per_restart_hold_rate'])} cases; --pick physics success "
          f"by number of restarts (groups of pooled seeds):")
    print(format_table(result))
    path = args.json or common.result_path(
        "restarts-needed", "" if args.objective == DEFAULT_OBJECTIVE else args.objective,
        device=source_device(doc))
    common.write_json(path, result)
    print(f"wrote {path}")
    return 0


def source_device(doc: dict) -> str:
    """The device part of the name of the result file that ``doc`` (a quality JSON) was
    measured on: ``cpu`` or the GPU's short name."""
    machine = doc.get("machine") or {}
    kind = machine.get("gpu_name") or machine.get("gpu")
    return (common.short_device_name(kind) or "gpu") if kind else "cpu"


if __name__ == "__main__":
    sys.exit(main())
