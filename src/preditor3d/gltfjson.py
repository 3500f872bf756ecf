"""glTF JSON to pygltflib's objects, fast: what ``pygltflib.GLTF2.from_json`` builds, without its cost.

pygltflib decodes through dataclasses-json, which re-inspects the type hints of every field of every
object: 1.3 s for the rigged robot's 160 KB of JSON (84 nodes, 520 accessors, 14 animations) that
``json.loads`` reads in 8 ms, paid on each read of a rigged asset (loading it, writing its result,
scoring it). This walks the same dataclasses with a plan made once per class and gives equal objects:
the same fields, defaults for missing keys, unknown keys dropped, numbers cast to the field's type as
dataclasses-json casts them (an integer ``1`` in a float field becomes ``1.0``), extensions and extras
as the JSON has them, and ``Primitive.attributes`` as :class:`pygltflib.Attributes` (``targets`` stay
plain dicts, as pygltflib leaves them). ``tests/test_gltfjson.py`` checks equality with pygltflib's own
decoding on every glTF file the project ships.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any, Callable

import pygltflib

Decoder = Callable[[Any], Any]


def gltf_from_dict(doc: dict[str, Any]) -> pygltflib.GLTF2:
    """The :class:`pygltflib.GLTF2` of a parsed glTF JSON object (``doc`` is not kept or changed)."""
    gltf = _decode(pygltflib.GLTF2, doc)
    for mesh in gltf.meshes:
        for prim in mesh.primitives:
            if prim.attributes:
                prim.attributes = pygltflib.Attributes(**prim.attributes)
    return gltf


def _decode(cls: type, value: dict[str, Any]) -> Any:
    if not isinstance(value, dict):
        raise TypeError(f"a glTF {cls.__name__} must be a JSON object, not {type(value).__name__}")
    kwargs = {}
    for name, decode in _plan(cls):
        if name in value:
            v = value[name]
            kwargs[name] = None if v is None else decode(v)
    return cls(**kwargs)


@functools.cache
def _plan(cls: type) -> tuple[tuple[str, Decoder], ...]:
    """Each init field of a dataclass with the decoder of its type."""
    hints = typing.get_type_hints(cls)
    return tuple((f.name, _decoder(hints[f.name])) for f in dataclasses.fields(cls) if f.init)


def _decoder(t: Any) -> Decoder:
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin is typing.Union:  # Optional[X]: None is handled by the caller
        inner = [a for a in args if a is not type(None)]
        return _decoder(inner[0]) if len(inner) == 1 else _json_copy
    if origin is list:
        item = _decoder(args[0]) if args else _json_copy
        return lambda v: [item(x) for x in v]
    if origin is dict:
        return _json_copy
    if dataclasses.is_dataclass(t):
        return functools.partial(_decode, t)
    if t in (int, float, str, bool):
        return lambda v: v if isinstance(v, t) else t(v)
    return _json_copy  # Any, and pygltflib's Attributes (a plain class it builds from the dict itself)


def _json_copy(v: Any) -> Any:
    """A copy of a JSON value's containers (the objects never share them with the parsed document)."""
    if isinstance(v, dict):
        return {k: _json_copy(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_json_copy(x) for x in v]
    return v
