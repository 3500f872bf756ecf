"""glTF JSON to pygltflib objects (preditor3d.gltfjson): equal to pygltflib's own decoding, types included."""

import dataclasses
import json
from pathlib import Path

import pygltflib
import pytest

from preditor3d.gltfjson import gltf_from_dict
from preditor3d.meshfiles import gltf_json

ASSETS = Path(__file__).resolve().parent.parent / "src" / "preditor3d" / "assets" / "meshes"
SHIPPED = sorted(ASSETS.rglob("*.glb"))


def tree(obj):
    """Every value with its type: dataclasses and Attributes by class and fields, containers recursively."""
    if dataclasses.is_dataclass(obj):
        return type(obj).__name__, tuple((f.name, tree(getattr(obj, f.name))) for f in dataclasses.fields(obj))
    if isinstance(obj, pygltflib.Attributes):
        return "Attributes", tuple(sorted((k, tree(v)) for k, v in vars(obj).items()))
    if isinstance(obj, dict):
        return "dict", tuple((k, tree(v)) for k, v in obj.items())
    if isinstance(obj, list):
        return "list", tuple(tree(v) for v in obj)
    return type(obj).__name__, obj


def pygltflibs(doc: dict) -> pygltflib.GLTF2:
    """What ``GLTF2().load`` builds from this JSON."""
    return pygltflib.GLTF2.from_json(json.dumps(doc), infer_missing=True)


def test_the_shipped_meshes_decode_as_pygltflib_decodes_them():
    assert len(SHIPPED) >= 6
    for path in SHIPPED:
        doc = gltf_json(path)
        before = json.dumps(doc)
        assert tree(gltf_from_dict(doc)) == tree(pygltflibs(doc)), path.name
        assert json.dumps(doc) == before  # the parsed document is left as it was


def test_casts_defaults_unknown_keys_and_nulls_as_pygltflib():
    doc = {
        "asset": {"version": "2.0", "generator": "hand"},
        "scene": 0,
        "scenes": [{"nodes": [0], "extras": {"deep": {"a": [1, 2]}}}],
        "nodes": [{"mesh": 0, "translation": [1, 2, 3], "rotation": [0, 0, 0, 1], "camera": 0,
                   "weights": [0.5], "unknown": 7, "name": None}],
        "cameras": [{"type": "perspective", "perspective": {"yfov": 1, "znear": 0}}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "_CUSTOM": 1}, "targets": [{"POSITION": 1}],
                                    "mode": 4}], "weights": [1]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [1, 0, 0, 1], "metallicFactor": 0,
                                                "baseColorTexture": {"index": 0}},
                       "alphaCutoff": 1, "doubleSided": True, "extensions": {"KHR_materials_unlit": {}}}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0],
                       "max": [1, 1.5, 2]},
                      {"componentType": 5126, "count": 3, "type": "VEC3",
                       "sparse": {"count": 1, "indices": {"bufferView": 0, "componentType": 5125},
                                  "values": {"bufferView": 0}}}],
        "bufferViews": [{"buffer": 0, "byteLength": 36}],
        "buffers": [{"byteLength": 36}],
        "animations": [{"channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
                        "samplers": [{"input": 0, "output": 0}]}],
        "extensionsUsed": ["KHR_materials_unlit"],
    }
    ours, theirs = gltf_from_dict(doc), pygltflibs(doc)
    assert tree(ours) == tree(theirs)
    assert ours.materials[0].alphaCutoff == 1.0 and isinstance(ours.materials[0].alphaCutoff, float)
    assert ours.cameras[0].perspective.zfar is None and ours.nodes[0].name is None
    assert vars(ours.meshes[0].primitives[0].attributes)["_CUSTOM"] == 1
    ours.scenes[0].extras["deep"]["a"].append(3)  # no container is shared with the parsed document
    assert doc["scenes"][0]["extras"]["deep"]["a"] == [1, 2]


def test_an_empty_document_gets_pygltflibs_defaults():
    assert tree(gltf_from_dict({})) == tree(pygltflibs({}))


def test_a_value_of_the_wrong_kind_raises():
    with pytest.raises((TypeError, ValueError, AttributeError)):
        gltf_from_dict({"nodes": [{"mesh": "zero"}]})
    with pytest.raises((TypeError, ValueError, AttributeError)):
        gltf_from_dict({"nodes": [[0]]})
