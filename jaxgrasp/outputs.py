"""The files and the printed summary of a CLI run: result.json, history.csv, pictures and
the checkpoint an interrupted run resumes from.

Every file is written to a temporary name and renamed into place, so an interrupted run never
leaves one half written.
"""

from __future__ import annotations

import json
import os

from jaxgrasp.atomic import write_npz, write_text
from jaxgrasp.config import ConfigError, RunConfig

__all__ = ["load_archive", "load_checkpoint", "save_checkpoint", "summary", "write_outputs"]


def save_checkpoint(directory: str, cfg: RunConfig, state, history: dict, wall: float,
                    archive=None):
    """The run so far, in ``directory``: the state, the history, the configuration and (with
    ``--candidates``) the archive of distinct grasps (:func:`load_archive`)."""
    from jaxgrasp.evolve import save_state

    os.makedirs(directory, exist_ok=True)
    save_state(os.path.join(directory, "checkpoint.npz"), state)
    if archive is not None:
        write_npz(os.path.join(directory, "archive.npz"),
                  **{k: v for k, v in archive._asdict().items() if v is not None})
    write_npz(os.path.join(directory, "history.npz"), **history, wall=wall)
    write_text(os.path.join(directory, "run_config.json"), json.dumps(cfg.to_dict(), indent=2))


def load_checkpoint(directory: str):
    """``(cfg, state, history, wall seconds)`` of a run saved by :func:`save_checkpoint`."""
    import numpy as np

    from jaxgrasp.evolve import load_state

    try:
        with open(os.path.join(directory, "run_config.json")) as f:
            cfg = RunConfig.from_dict(json.load(f))
        state = load_state(os.path.join(directory, "checkpoint.npz"))
        with np.load(os.path.join(directory, "history.npz")) as h:
            history = {k: list(h[k]) for k in ("best", "mean", "feasible_fraction")}
            wall = float(h["wall"])
    except FileNotFoundError as e:
        raise ConfigError(f"--resume {directory}: no checkpoint there ({e.filename})") from None
    except (ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise ConfigError(f"--resume {directory}: unreadable checkpoint ({e})") from None
    k = cfg.restarts
    if (state.population.ndim == 3) != (k > 1) or (k > 1 and state.population.shape[0] != k):
        raise ConfigError(f"--resume {directory}: unreadable checkpoint (its state does not hold "
                          f"the {k} restart(s) of run_config.json)")
    return cfg, state, history, wall


def load_archive(directory: str):
    """The :class:`~jaxgrasp.candidates.Archive` a checkpoint holds, or None."""
    import numpy as np

    from jaxgrasp.candidates import Archive

    path = os.path.join(directory, "archive.npz")
    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as a:
            return Archive(*(a[f] for f in Archive._fields[:3]),
                           a["descriptors"] if "descriptors" in a else None)
    except (ValueError, KeyError, OSError) as e:
        raise ConfigError(f"--resume {directory}: unreadable archive.npz ({e})") from None


def _weighted(result: dict) -> dict:  # the terms that carry weight: summary and picture
    return {k: v for k, v in result["components"].items() if result["weights"].get(k)}


def summary(result: dict) -> str:
    """The printed summary: the fitness, the terms that carry weight, the quality block."""
    lines = [f"jaxgrasp {result['jaxgrasp_version']}: {result['preset']} "
             f"({result['hand']['name']} hand, {result['object']['label']}), "
             f"population {result['population']}, {result['generations']} generations, "
             f"seed {result['seed']}",
             f"  fitness   {result['fitness']:.4f}   feasible: {result['feasible']}"]
    weighted = _weighted(result)
    width = max([16] + [len(name) for name in weighted])
    for name, value in weighted.items():
        lines.append(f"  {name:<{width}} {value:10.4f}   x weight {result['weights'][name]:g}")
    qual = result.get("quality")
    if qual:
        lines.append(f"  quality: Q1 {qual['epsilon']:.4f}, force closure "
                     f"{'yes' if qual['force_closure'] else 'no'}, "
                     f"{qual['fingers_touching']:g} fingertips touching")
        if qual["fingers_touching"] == 0:
            lines.append("  no fingertip touches the object: no grasp was found (is the object "
                         "within the hand's reach? see --position, or --wrist free)")
    if result.get("restarts"):
        fits = ", ".join("—" if v is None else f"{v:.4f}" for v in result["restart_best_fitness"])
        lines.append(f"  best of {result['restarts']} restarts: restart {result['best_restart']} "
                     f"(best fitness per restart: {fits})")
    if result.get("pick") == "physics":
        held = " ".join("held" if h else "failed" for h in result["restart_physics_success"])
        lines.append(f"  pick physics: restart {result['best_restart']} is the best that holds "
                     f"in the MuJoCo hold test (restarts: {held})"
                     if any(result["restart_physics_success"]) else
                     "  pick physics: no restart holds in the MuJoCo hold test; reporting the "
                     "best fitness")
    if "candidates" in result:
        n, held = len(result["candidates"]), result["candidates_holding"]
        lines.append(f"  candidates: {n} distinct grasps touching the object, {held} hold in "
                     f"the MuJoCo hold test; reporting candidate {result['best_candidate']}"
                     if n else "  candidates: no grasp of the search touches the object; "
                     "reporting the best fitness")
    eps = result["evaluations_per_s"]
    if eps:
        lines.append(f"  wall time {result['wall_time_s']:.2f} s (compilation included), "
                     f"{result['evaluations']} evaluations ({eps / 1e6:.2f} M/s)")
    if result.get("validation"):
        v = result["validation"]
        where = f", {v['max_penetration_body']}" if v.get("max_penetration_body") else ""
        lines.append(f"  physics: {'HELD' if v['success'] else 'FAILED'} "
                     f"({sum(d['passed'] for d in v['directions'].values())}/6 directions, "
                     f"{v['fingers_in_contact']} fingers in contact, max penetration "
                     f"{v['max_penetration']:.3f} in = {25.4 * v['max_penetration']:.2f} mm"
                     f"{where})")
    return "\n".join(lines)


def write_outputs(directory: str, result: dict, history: dict, problem, q, plots: bool = True,
                  candidates=None) -> list[str]:
    """result.json, history.csv and (``plots``) grasp.png and convergence.png of genome ``q``;
    with ``candidates`` (:func:`~jaxgrasp.search.candidate_grasps`) also preview.html (needs
    plotly; without it a note says so). Returns the names of the files written."""
    os.makedirs(directory, exist_ok=True)
    write_text(os.path.join(directory, "result.json"), json.dumps(result, indent=2))
    rows = zip(history["best"], history["mean"], history["feasible_fraction"])
    lines = ["generation,best,mean,feasible_fraction"] + [
        f"{i},{','.join(f'{v:.7g}' for v in row)}" for i, row in enumerate(rows, 1)]
    write_text(os.path.join(directory, "history.csv"),  # the csv module's line ends
                  "".join(line + "\r\n" for line in lines))
    written = ["result.json", "history.csv"]
    if plots:
        from jaxgrasp import viz

        title = (f"{result['preset']}: fitness {result['fitness']:.3f}"
                 f"{'' if result['feasible'] else ' (INFEASIBLE)'}")
        joints, seen = problem.pose(q)
        viz.plot_grasp(problem.hand, joints, seen, result["sphere_radius"], title=title,
                       components=_weighted(result),
                       path=os.path.join(directory, "grasp.png"))
        viz.plot_convergence(history, path=os.path.join(directory, "convergence.png"))
        written += ["grasp.png", "convergence.png"]
    if candidates:
        try:
            write_candidate_preview(os.path.join(directory, "preview.html"), problem,
                                    candidates, title=f"{result['preset']}: "
                                    f"{result['hand']['name']} hand, {result['object']['label']}")
            written.append("preview.html")
        except ImportError as e:
            print(f"  note: {e}")
    return written


def write_candidate_preview(path: str, problem, candidates, title=None) -> str:
    """preview.html of :func:`~jaxgrasp.search.candidate_grasps` (:mod:`jaxgrasp.preview`),
    written atomically."""
    import numpy as np

    from jaxgrasp import preview

    entries = []
    for c in candidates:
        q, _ = problem.pose(c["genome"])
        r = c["report"]
        meshes = preview.hand_meshes(problem.hand, q)
        if "wrist" in r:  # the hand moved to its wrist pose, around the object as given
            rot, t = np.asarray(r["wrist"]["rotation"]), np.asarray(r["wrist"]["position"])
            meshes = [(np.asarray(v) @ rot.T + t, f) for v, f in meshes]
        entries.append({"meshes": meshes,
                        "fitness": r["fitness"], "feasible": r["feasible"],
                        "components": r["components"], "q1": r["quality"]["epsilon"],
                        "verdict": c.get("physics"), "label": f"candidate {c['rank']}"})
    tmp = path + ".tmp.html"
    preview.write_preview(tmp, problem.obj.geometry(), entries, title=title)
    os.replace(tmp, path)
    return path
