"""Objects by name: :func:`make_object` (a kind and its dimensions) and :func:`describe_object`
(the JSON-ready description that result.json stores).

Kinds and their dimensions (inches; ``position [3]`` and ``rotation [3, 3]`` for every kind):

* ``"box"``: ``size [3]`` full side lengths (:class:`~jaxgrasp.objects.Box`);
* ``"sphere"``: ``radius`` (:class:`~jaxgrasp.shapes.Sphere`);
* ``"cylinder"``, ``"capsule"``: ``radius``, ``height`` (the cylindrical part; axis = object
  ``z``);
* ``"ellipsoid"``: ``radii [3]`` semi-axes;
* ``"mesh"``: ``mesh`` (a file path), ``scale`` (default 1), ``unit`` (``"m"`` default or
  ``"in"``), ``max_radius`` (the largest virtual-sphere radius its tables serve, in; default
  :func:`~jaxgrasp.meshes.load_mesh`'s) (:func:`~jaxgrasp.meshes.load_mesh`).
"""

from __future__ import annotations

import numpy as np

from jaxgrasp.objects import Box
from jaxgrasp.shapes import Capsule, Cylinder, Ellipsoid, Sphere

__all__ = ["KINDS", "make_object", "describe_object"]

#: Each kind's required and optional dimension names (besides ``position`` and ``rotation``).
KINDS = {
    "box": (("size",), ()),
    "sphere": (("radius",), ()),
    "cylinder": (("radius", "height"), ()),
    "capsule": (("radius", "height"), ()),
    "ellipsoid": (("radii",), ()),
    "mesh": (("mesh",), ("scale", "unit", "max_radius")),
}


def make_object(kind: str, **dims):
    """The object of ``kind`` with dimensions ``dims`` (see the module docstring).

    Raises:
        ValueError: an unknown kind (the message lists the known ones), a missing or
            unexpected dimension, or a bad value (from the object's constructor).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown object kind {kind!r}; known kinds: {', '.join(KINDS)}.")
    required, optional = KINDS[kind]
    allowed = set(required) | set(optional) | {"position", "rotation"}
    extra = sorted(set(dims) - allowed)
    if extra:
        raise ValueError(f"object kind {kind!r} takes {', '.join(sorted(allowed))}; got "
                         f"unexpected {', '.join(extra)}.")
    missing = [k for k in required if dims.get(k) is None]
    if missing:
        raise ValueError(f"object kind {kind!r} needs {', '.join(missing)}.")
    pose = {"position": dims.get("position", (0.0, 0.0, 0.0)), "rotation": dims.get("rotation")}
    if pose["position"] is None:
        pose["position"] = (0.0, 0.0, 0.0)
    if kind == "box":
        return Box(dims["size"], **pose)
    if kind == "sphere":
        return Sphere(dims["radius"], **pose)
    if kind == "cylinder":
        return Cylinder(dims["radius"], dims["height"], **pose)
    if kind == "capsule":
        return Capsule(dims["radius"], dims["height"], **pose)
    if kind == "ellipsoid":
        return Ellipsoid(dims["radii"], **pose)
    from jaxgrasp.meshes import load_mesh

    try:
        import trimesh  # noqa: F401
    except ModuleNotFoundError:
        raise ValueError("mesh objects need trimesh: pip install 'jaxgrasp[mesh]'") from None
    tables = {} if dims.get("max_radius") is None else {"max_radius": float(dims["max_radius"])}
    return load_mesh(dims["mesh"], scale=dims.get("scale", 1.0), unit=dims.get("unit", "m"),
                     **pose, **tables)


def _plain(v):
    a = np.asarray(v, float)
    return a.tolist() if a.ndim else float(a)


def describe_object(obj) -> dict:
    """A JSON-ready description of an object, for result.json: ``type`` (the kind),
    ``dimensions`` (inches) or, for a mesh, ``file``, ``scale`` and ``source_unit``;
    ``position`` and ``rotation`` (the pose it was placed with) and ``unit: "inch"``."""
    g = obj.geometry()
    out = {"type": g.kind}
    if g.kind == "mesh":
        out.update(file=g.source["file"], scale=float(g.source["scale"]),
                   source_unit=g.source["unit"])
    else:
        out["dimensions"] = {k: _plain(v) for k, v in g.dims.items()}
    out.update(position=_plain(g.position), rotation=_plain(g.rotation), unit="inch",
               label=g.label)
    return out
