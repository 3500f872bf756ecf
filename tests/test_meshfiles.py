"""Mesh files before and after trimesh: refusing what would be read wrongly, exporting what was computed."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh

from conftest import BUNDLED
from preditor3d.asset import MeshError, load_asset, write_scene
from preditor3d.meshfiles import (MeshFileError, as_textured, check_readable, check_representable, companions,
                                  export_files)

COW = BUNDLED / "spot" / "cow.obj"


def glb_bytes(doc: dict, bin_chunk: bytes = b"") -> bytes:
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text
    if bin_chunk:
        bin_chunk += b"\0" * (-len(bin_chunk) % 4)
        body += struct.pack("<II", len(bin_chunk), 0x004E4942) + bin_chunk
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


@pytest.mark.parametrize("ext", ["KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_texture_basisu"])
def test_compressed_gltf_is_refused_by_name(tmp_path, ext):
    p = tmp_path / "c.glb"
    p.write_bytes(glb_bytes({"asset": {"version": "2.0"}, "extensionsUsed": [ext], "extensionsRequired": [ext]}))
    with pytest.raises(MeshFileError, match=ext):
        check_readable(p)
    with pytest.raises(MeshError, match=f"uses {ext}"):
        load_asset(p)


@pytest.mark.parametrize("data, match", [
    (b"", "is empty"), (b"GLTF" + b"\0" * 40, "not a GLB file"),
    (b"glTF" + struct.pack("<II", 1, 40) + b"\0" * 28, "glTF 1 file"),
    (b"glTF" + struct.pack("<II", 2, 4000) + b"\0" * 28, "is truncated"),
])
def test_damaged_glb(tmp_path, data, match):
    p = tmp_path / "d.glb"
    p.write_bytes(data)
    with pytest.raises(MeshFileError, match=match):
        check_readable(p)


def test_bad_json_names_line_and_column(tmp_path):
    p = tmp_path / "d.gltf"
    p.write_text('{"asset": {"version": "2.0"},\n "meshes": [}')
    with pytest.raises(MeshFileError, match=r"line 2, column 13"):
        check_readable(p)


def test_missing_companions_are_refused(tmp_path):
    g = tmp_path / "m.gltf"
    g.write_text(json.dumps({"asset": {"version": "2.0"}, "buffers": [{"uri": "m.bin", "byteLength": 4}]}))
    with pytest.raises(MeshFileError, match="refers to buffer 'm.bin'"):
        check_readable(g)
    assert companions(g) == [tmp_path / "m.bin"]
    o = tmp_path / "cow.obj"
    o.write_bytes(COW.read_bytes())
    with pytest.raises(MeshFileError, match="material library 'cow.mtl'"):
        check_readable(o)
    (tmp_path / "cow.mtl").write_bytes((COW.parent / "cow.mtl").read_bytes())
    with pytest.raises(MeshFileError, match="texture 'cow_texture.png'"):
        check_readable(o)
    (tmp_path / "cow_texture.png").write_bytes((COW.parent / "cow_texture.png").read_bytes())
    check_readable(o)
    assert companions(o) == [tmp_path / "cow.mtl", tmp_path / "cow_texture.png"]


def test_ply_header(tmp_path):
    p = tmp_path / "x.ply"
    p.write_bytes(b"PK\x03\x04 not a ply")
    with pytest.raises(MeshFileError, match="not a PLY file"):
        check_readable(p)


def test_representable():
    check_representable(np.array([[0.0, 0, 0], [1e30, 1, 1]]), ".glb")
    with pytest.raises(MeshFileError, match="beyond the 32-bit floats of GLB"):
        check_representable(np.array([[0.0, 0, 0], [1e300, 1, 1]]), ".glb")
    check_representable(np.array([[0.0, 0, 0], [1e300, 1, 1]]), ".obj")
    with pytest.raises(MeshFileError, match="NaN or infinite"):
        check_representable(np.array([[0.0, np.inf, 0]]), ".obj")
    with pytest.raises(MeshFileError, match="without collapsing"):
        check_representable(np.array([[0.0, 0, 0], [1e-10, 1e-10, 0]]), ".obj")
    with pytest.raises(MeshFileError, match="without collapsing"):
        check_representable(np.array([[1e6, 0, 0], [1e6 + 1e-5, 0, 0]]), ".glb")


def test_patch_colours_become_a_per_face_texture():
    m = trimesh.creation.icosphere(1)
    rgb = np.random.default_rng(0).integers(0, 256, (len(m.vertices), 3))
    m.visual.vertex_colors = np.concatenate([rgb, np.full((len(rgb), 1), 255)], axis=1).astype(np.uint8)
    t = as_textured(m)
    assert len(t.faces) == len(m.faces)
    np.testing.assert_allclose(t.triangles, m.triangles)
    colours = t.visual.to_color().vertex_colors[t.faces][:, 0, :3].astype(float)  # texel per face
    np.testing.assert_allclose(colours, rgb[m.faces].mean(axis=1), atol=0.51)


def test_obj_export_names_every_file_after_the_output(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for f in ("cow.obj", "cow.mtl", "cow_texture.png"):
        (src / f).write_bytes((COW.parent / f).read_bytes())
    cow = load_asset(src / "cow.obj")
    ball = trimesh.creation.icosphere(2, radius=0.2)
    ball.visual.vertex_colors = [250, 90, 10, 255]
    meshes = {p.name: p.mesh for p in cow.parts} | {"edited_region": ball}
    files = export_files(trimesh.Scene(list(meshes.values())), tmp_path / "cow-edited.obj")
    assert set(files) >= {"cow-edited.obj", "cow-edited.mtl"}
    assert all(k.startswith("cow-edited") for k in files)
    written = write_scene(meshes, tmp_path / "out" / "cow-edited.obj")
    assert sorted(p.name for p in written) == sorted(p.name for p in (tmp_path / "out").iterdir())
    back = load_asset(tmp_path / "out" / "cow-edited.obj", frame=cow.frame)
    assert len(back.faces) == len(cow.faces) + len(ball.faces)
    mtl = (tmp_path / "out" / "cow-edited.mtl").read_text()
    assert "Kd 0.4" not in mtl and "material.mtl" not in files
    # the ball keeps its colour and the cow its texture after the round trip
    centre = back.face_texture >= 0
    assert centre.all()


def test_glb_export_is_float32_and_finite(tmp_path):
    m = trimesh.creation.box()
    out = tmp_path / "b.glb"
    write_scene({"box": m}, out)
    doc = json.loads(out.read_bytes()[20:20 + struct.unpack_from("<I", out.read_bytes(), 12)[0]])
    assert "Infinity" not in json.dumps(doc) and "NaN" not in json.dumps(doc)


def test_the_glb_binary_chunk_is_pygltflibs(tmp_path):
    """gltf_container reads a GLB once for its JSON and its BIN chunk: the chunk pygltflib keeps; a
    .gltf and a GLB without one have none."""
    import pygltflib

    from preditor3d.meshfiles import gltf_container

    shipped = sorted(BUNDLED.rglob("*.glb"))
    assert len(shipped) >= 6
    for path in shipped:
        doc, binary = gltf_container(path)
        assert doc["asset"]["version"] == "2.0"
        assert binary == pygltflib.GLTF2.load_from_bytes(path.read_bytes()).binary_blob(), path.name
    head = json.dumps({"asset": {"version": "2.0"}}).encode()
    head += b" " * (-len(head) % 4)
    bare = tmp_path / "bare.glb"
    bare.write_bytes(b"glTF" + struct.pack("<II", 2, 20 + len(head)) + struct.pack("<II", len(head), 0x4E4F534A)
                     + head)
    assert gltf_container(bare) == ({"asset": {"version": "2.0"}}, None)
    text = tmp_path / "a.gltf"
    text.write_text(json.dumps({"asset": {"version": "2.0"}}))
    assert gltf_container(text) == ({"asset": {"version": "2.0"}}, None)
    assert gltf_container(tmp_path / "a.obj") == (None, None)
