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

__all__ = ["GraspFileError", "load_grasp", "object_from_record",
           "validate_result", "main"]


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
    """``(hand, object, q)`` from a RESULT.json path or its parsed dict.

    Reads ``hand`` (a name for ``jaxgrasp.hands.get_hand``, "salisbury" if absent; or
    ``{"name", "model_path" (or "model_file"), "fingertips"}`` of a hand read from its MJCF,
    rebuilt with ``jaxgrasp.mjcf.from_mjcf``), ``joint_angles`` [F][J] (rad; or ``joints``
    {MJCF joint name: angle}) and ``object`` ({type "box", size [3] (full side lengths,
    in), position [3] (in, hand frame), rotation 3x3 (hand-from-object; identity if
    absent)}, or another kind, see :func:`object_from_record`).

    Raises:
        GraspFileError: with a one-line message on any missing or malformed field.
    """
    data = _read(source)
    hand = _hand_from_record(data.get("hand", "salisbury"))
    q = _joint_angles(data, hand)
    obj = data.get("object")
    if not isinstance(obj, dict):
        raise GraspFileError("missing or malformed field 'object' (expected an object)")
    if isinstance(data.get("object_in_hand"), dict):  # a free wrist: the object as the hand saw it
        obj = dict(obj, **{k: data["object_in_hand"][k] for k in ("position", "rotation")
                           if k in data["object_in_hand"]})
    return hand, object_from_record(obj), q


def _hand_from_record(record):
    """A built-in hand by name, or a hand read from ``record["model_path"]``."""
    from jaxgrasp.hands import get_hand

    if isinstance(record, dict) and record.get("spec"):  # what --hand said, as the CLI read it
        try:
            return get_hand(record["spec"], fingertips=record.get("fingertip_selection"))
        except ValueError as e:
            raise GraspFileError(f"hand {record['spec']}: {e}") from None
    if isinstance(record, dict) and (record.get("model_path") or record.get("model_file")):
        return _model_hand(record)
    name = record.get("name", "salisbury") if isinstance(record, dict) else record
    if not isinstance(name, str):
        raise GraspFileError("'hand' must be a hand name (string)")
    try:
        return get_hand(name)
    except ValueError as e:
        raise GraspFileError(str(e)) from None


def _model_hand(record: dict):
    """Seam: the hand of a result.json that records ``hand.model_path`` (or
    ``hand.model_file``) and the ``fingertips`` it was read with, rebuilt by
    ``jaxgrasp.mjcf.from_mjcf``."""
    path = Path(str(record.get("model_path") or record.get("model_file")))
    if not path.is_file():
        raise GraspFileError(f"hand model {path}: no such file")
    try:
        from jaxgrasp.mjcf import from_mjcf
    except ModuleNotFoundError:
        raise GraspFileError("a hand read from a model needs jaxgrasp.mjcf") from None
    try:
        return from_mjcf(str(path), fingertips=record.get("fingertips"))
    except ValueError as e:
        raise GraspFileError(f"hand model {path}: {e}") from None


def _joint_angles(data: dict, hand) -> np.ndarray:
    """``[F, J]`` from ``joint_angles``, or from ``joints`` {name: angle} through
    ``hand.info.joint_names`` (padding and coupled entries 0)."""
    F, J = hand.lower.shape
    if "joint_angles" in data:
        return _array(data["joint_angles"], (F, J), "'joint_angles'")
    joints = data.get("joints")
    if not isinstance(joints, dict):
        raise GraspFileError("missing field 'joint_angles'")
    coupled = {(c.finger, c.joint) for c in hand.info.couplings}
    q = np.zeros((F, J))
    for f, row in enumerate(hand.info.joint_names):
        for j, name in enumerate(row):
            if name is None or (f, j) in coupled:
                continue
            if name not in joints:
                raise GraspFileError(f"'joints' lacks joint {name!r}")
            q[f, j] = _array(joints[name], (), f"'joints.{name}'")
    return q


_PRIMITIVE_DIMS = {"sphere": ("radius",), "cylinder": ("radius", "height"),
                   "capsule": ("radius", "height"), "ellipsoid": ("radii",)}


def object_from_record(obj: dict):
    """Seam: the object of a result.json ``object`` record (inches, hand frame).

    ``box``: a :class:`~jaxgrasp.objects.Box`. ``sphere`` (radius), ``cylinder`` and
    ``capsule`` (radius, height), ``ellipsoid`` (radii [3]): that primitive
    (:func:`jaxgrasp.object_kinds.make_object`). ``mesh``: the file again
    (:func:`jaxgrasp.meshes.load_mesh` with the recorded ``scale``, ``source_unit`` and pose).

    Raises:
        GraspFileError: on a missing or malformed field or an unknown kind.
    """
    from jaxgrasp.objects import Box

    kind = obj.get("type", "box")
    if obj.get("unit", "inch") not in ("inch", "in"):
        raise GraspFileError(f"object unit {obj.get('unit')!r} not supported (only 'inch')")
    if "position" not in obj:
        raise GraspFileError("missing field 'object.position'")
    pos = _array(obj["position"], (3,), "'object.position'")
    rot = _array(obj.get("rotation", np.eye(3).tolist()), (3, 3), "'object.rotation'")
    if kind == "box":
        if "size" not in obj:
            raise GraspFileError("missing field 'object.size'")
        size = _array(obj["size"], (3,), "'object.size'")
        try:
            return Box(size=size, position=pos, rotation=rot)
        except ValueError as e:
            raise GraspFileError(f"invalid object: {e}") from None
    if kind in _PRIMITIVE_DIMS:
        from jaxgrasp.object_kinds import make_object

        dims = {}
        for key in _PRIMITIVE_DIMS[kind]:
            if key not in obj:
                raise GraspFileError(f"missing field 'object.{key}'")
            dims[key] = _array(obj[key], (3,) if key == "radii" else (), f"'object.{key}'")
        try:
            return make_object(kind, **dims, position=pos, rotation=rot)
        except ValueError as e:
            raise GraspFileError(f"invalid object: {e}") from None
    if kind == "mesh":
        from jaxgrasp.meshes import load_mesh

        if "file" not in obj:
            raise GraspFileError("missing field 'object.file'")
        try:
            return load_mesh(obj["file"], scale=float(obj.get("scale", 1.0)), position=pos,
                             rotation=rot, unit=obj.get("source_unit", "m"))
        except (ValueError, OSError, TypeError) as e:
            raise GraspFileError(f"invalid mesh object: {e}") from None
    raise GraspFileError(f"object type {kind!r} not supported (box, sphere, cylinder, "
                         "capsule, ellipsoid, mesh)")


def validate_result(source: str | Path | dict,
                    config: ValidationConfig | None = None) -> dict[str, Any]:
    """Hold test for one RESULT.json (path or dict): the JSON-ready dict of
    :class:`~jaxgrasp.physics.ValidationResult` plus ``verdict`` (one line) and ``config``.
    This is what ``jaxgrasp.run --validate`` calls. Needs mujoco."""
    from jaxgrasp.physics import ValidationConfig, validate_grasp

    cfg = config or ValidationConfig()
    hand, obj, q = load_grasp(source)
    res = validate_grasp(hand, obj, q, cfg)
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
        from jaxgrasp.physics import SQUEEZES, ValidationConfig, validate_grasp, validate_many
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
    p.add_argument("--squeeze", choices=SQUEEZES, default=d.squeeze,
                   help="depth: every fingertip's target moves --squeeze-depth towards the "
                        "object; balanced: the fingertips within --squeeze-depth press with "
                        "balanced forces (default depth)")
    p.add_argument("--squeeze-force", type=float, default=d.squeeze_force,
                   help=f"the balanced squeeze's total normal force, N (default "
                        f"{d.squeeze_force:g})")
    p.add_argument("--squeeze-friction", type=float, default=d.squeeze_friction,
                   help=f"the friction coefficient the balanced forces may use (default "
                        f"{d.squeeze_friction:g})")
    p.add_argument("--kp", type=float, default=d.kp,
                   help=f"position-actuator stiffness of the built-in hand, N m/rad (default "
                        f"{d.kp})")
    p.add_argument("--model-kp", type=float, default=None,
                   help="the gain of a model hand's position servos, N m/rad (default: the "
                        "model's own)")
    p.add_argument("--force-per-mass", type=float, default=d.force_per_mass,
                   help=f"external force / object mass, N/kg (default {d.force_per_mass})")
    p.add_argument("--friction", type=float, default=d.friction[0],
                   help=f"sliding friction (default {d.friction[0]})")
    args = p.parse_args(argv)
    if args.model_kp is not None and not (math.isfinite(args.model_kp) and args.model_kp > 0):
        print(f"error: --model-kp must be a positive number, got {args.model_kp}",
              file=sys.stderr)
        return 2
    try:
        cfg = d.replace(squeeze_depth=args.squeeze_depth, kp=args.kp, model_kp=args.model_kp,
                        force_per_mass=args.force_per_mass,
                        friction=(args.friction, d.friction[1]), squeeze=args.squeeze,
                        squeeze_force=args.squeeze_force,
                        squeeze_friction=args.squeeze_friction)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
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
