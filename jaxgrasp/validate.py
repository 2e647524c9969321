"""Validate grasps in physics: ``python -m jaxgrasp.validate RESULT.json [--json FILE]``.

Loads a grasp written by ``python -m jaxgrasp.run`` into MuJoCo (the object as a free body,
the fingers position-controlled), squeezes, and pushes the object with a force of 10·m along
each of ±x, ±y, ±z for 2 s (see docs/physics.md and :mod:`jaxgrasp.physics`). Prints one
verdict line per file. Exit status: 0 every grasp holds, 1 some grasp does not hold,
2 bad input (a one-line error on stderr, no traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the physics needs mujoco (the physics extra): imported where it is used
    from jaxgrasp.physics import ValidationConfig, ValidationResult

__all__ = ["GraspFileError", "load_grasp", "validate_result", "main"]


class GraspFileError(ValueError):
    """A RESULT.json that is missing, unreadable or lacks valid fields."""


def _array(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise GraspFileError(f"{what} must be numbers of shape {list(shape)}") from None
    if shape and arr.shape != shape:
        raise GraspFileError(f"{what} must have shape {list(shape)}, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise GraspFileError(f"{what} must be finite")
    return arr


def _read(source: str | Path | dict) -> dict:
    if isinstance(source, dict):
        return source
    path = Path(source)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise GraspFileError(f"{path}: no such file") from None
    except OSError as e:
        raise GraspFileError(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise GraspFileError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(data, dict):
        raise GraspFileError(f"{path}: expected a JSON object at the top level")
    return data


def load_grasp(source: str | Path | dict):
    """``(hand, box, q)`` from a RESULT.json path or its parsed dict.

    Reads ``joint_angles`` [F][J] (rad), ``object`` {type "box", size [3] (full side
    lengths, in), position [3] (in, hand frame), rotation 3x3 (hand-from-object; identity if
    absent)} and ``hand`` (a name for ``jaxgrasp.hands.get_hand``; "salisbury" if absent).

    Raises:
        GraspFileError: with a one-line message on any missing or malformed field.
    """
    from jaxgrasp.hands import get_hand
    from jaxgrasp.objects import Box

    data = _read(source)
    name = data.get("hand", "salisbury")
    if isinstance(name, dict):  # tolerate {"name": ...}
        name = name.get("name", "salisbury")
    if not isinstance(name, str):
        raise GraspFileError("'hand' must be a hand name (string)")
    try:
        hand = get_hand(name)
    except ValueError as e:
        raise GraspFileError(str(e)) from None
    F, J = hand.lower.shape
    if "joint_angles" not in data:
        raise GraspFileError("missing field 'joint_angles'")
    q = _array(data["joint_angles"], (F, J), "'joint_angles'")
    obj = data.get("object")
    if not isinstance(obj, dict):
        raise GraspFileError("missing or malformed field 'object' (expected an object)")
    if obj.get("type", "box") != "box":
        raise GraspFileError(f"object type {obj.get('type')!r} not supported (only 'box')")
    for key in ("size", "position"):
        if key not in obj:
            raise GraspFileError(f"missing field 'object.{key}'")
    size = _array(obj["size"], (3,), "'object.size'")
    pos = _array(obj["position"], (3,), "'object.position'")
    rot = _array(obj.get("rotation", np.eye(3).tolist()), (3, 3), "'object.rotation'")
    try:
        box = Box(size=size, position=pos, rotation=rot)
    except ValueError as e:
        raise GraspFileError(f"invalid object: {e}") from None
    return hand, box, q


def validate_result(source: str | Path | dict,
                    config: ValidationConfig | None = None) -> dict[str, Any]:
    """Hold test for one RESULT.json (path or dict): the JSON-ready dict of
    :class:`~jaxgrasp.physics.ValidationResult` plus ``verdict`` (one line) and ``config``.
    This is what ``jaxgrasp.run --validate`` calls. Needs mujoco."""
    from jaxgrasp.physics import ValidationConfig, validate_grasp

    cfg = config or ValidationConfig()
    hand, box, q = load_grasp(source)
    res = validate_grasp(hand, box, q, cfg)
    return _report(res, cfg)


def _report(res: ValidationResult, cfg: ValidationConfig) -> dict[str, Any]:
    out = res.to_dict()
    out["verdict"] = res.verdict()
    out["config"] = {k: (list(v) if isinstance(v, tuple) else v)
                     for k, v in vars(cfg).items()}
    return out


def _json_safe(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    return x


def main(argv: Sequence[str] | None = None) -> int:
    try:
        from jaxgrasp.physics import ValidationConfig, validate_grasp, validate_many
    except ModuleNotFoundError as e:
        print(f"error: the hold test needs {e.name}: pip install 'jaxgrasp[physics]'",
              file=sys.stderr)
        return 2
    p = argparse.ArgumentParser(
        prog="python -m jaxgrasp.validate",
        description="Physics hold test (MuJoCo, DexGraspBench-style) of jaxgrasp results.")
    p.add_argument("results", nargs="+", help="RESULT.json file(s) from jaxgrasp.run")
    p.add_argument("--json", metavar="FILE", help="write the report (object; list if many)")
    p.add_argument("--processes", type=int, default=None,
                   help="CPU MuJoCo worker processes for several files (default: CPUs)")
    d = ValidationConfig()
    p.add_argument("--squeeze-depth", type=float, default=d.squeeze_depth,
                   help=f"fingertip squeeze travel towards the object, in (default "
                        f"{d.squeeze_depth})")
    p.add_argument("--kp", type=float, default=d.kp,
                   help=f"position-actuator stiffness, N m/rad (default {d.kp})")
    p.add_argument("--force-per-mass", type=float, default=d.force_per_mass,
                   help=f"external force / object mass, N/kg (default {d.force_per_mass})")
    p.add_argument("--friction", type=float, default=d.friction[0],
                   help=f"sliding friction (default {d.friction[0]})")
    args = p.parse_args(argv)
    cfg = d.replace(squeeze_depth=args.squeeze_depth, kp=args.kp,
                    force_per_mass=args.force_per_mass,
                    friction=(args.friction, d.friction[1]))
    try:
        grasps = [load_grasp(r) for r in args.results]
    except GraspFileError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        if len(grasps) == 1:
            results = [validate_grasp(*grasps[0], cfg)]
        else:
            results = validate_many(grasps, processes=args.processes, config=cfg)
    except Exception as e:  # MuJoCo compile errors etc.: one line, no traceback
        print(f"error: physics validation failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    reports = [_report(r, cfg) for r in results]
    for path, rep in zip(args.results, reports, strict=True):
        prefix = f"{path}: " if len(reports) > 1 else ""
        print(prefix + rep["verdict"])
    if args.json:
        payload = reports[0] if len(reports) == 1 else [
            dict(rep, file=str(path)) for path, rep in zip(args.results, reports, strict=True)]
        try:
            Path(args.json).write_text(json.dumps(_json_safe(payload), indent=2) + "\n")
        except OSError as e:
            print(f"error: cannot write {args.json}: {e.strerror or e}", file=sys.stderr)
            return 2
    return 0 if all(r.success for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
