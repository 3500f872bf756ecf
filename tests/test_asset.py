"""Mesh loading: every colour source, scene flattening, the unit frame, errors, and writing back."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import BUNDLED, CHARACTER, COW, DUCK
from PIL import Image

from preditor3d.asset import (
    DEFAULT_ALBEDO,
    MeshError,
    Part,
    asset_from_parts,
    linear_to_srgb,
    load_asset,
    srgb_to_linear,
    vertex_colors_for_gltf,
    write_scene,
)
from preditor3d.cameras import Camera, Rig
from preditor3d.render import render
from preditor3d.types import Frame

PBR = trimesh.visual.material.PBRMaterial
TOL = 1.0 / 255.0 + 1e-6  # one 8-bit step


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def front_rig(size: int = 64, azimuth: float = 0.0, elevation: float = 0.0) -> Rig:
    return Rig("t", (Camera.orbit(azimuth, elevation, 40.0, 2.2, size, size),))


def quad_plane(uv_visual_factory) -> trimesh.Trimesh:
    """A 2×2 square in the z=0 plane facing +Z with UVs (0,0)…(1,1) over it."""
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False, visual=uv_visual_factory(uv))


# sRGB colours of a texture's 4 quadrants: image row 0 is the top (v = 1 in OpenGL's UV convention)
QUADRANTS = np.array([[[230, 30, 40], [40, 200, 60]], [[30, 50, 220], [240, 220, 20]]], dtype=np.uint8)
#: 16×16 texture made of the 4 quadrants, so bilinear filtering is exact around each quadrant's centre
QUADRANT_TEXTURE = np.kron(QUADRANTS, np.ones((8, 8, 1), dtype=np.uint8))


def expect_quadrants(views, rig):
    """The texel at image (row, col) shows at the plane's point u = (col+0.5)/2, v = 1 − (row+0.5)/2."""
    cam = rig[0]
    for r in range(2):
        for c in range(2):
            u, v = (c + 0.5) / 2, 1 - (r + 0.5) / 2
            x, y = u - 0.5, v - 0.5  # the plane spans [-0.5, 0.5]² in the unit frame
            row, col, inside = cam.pixel_index(np.array([[x, y, 0.0]]))
            assert inside[0]
            np.testing.assert_allclose(views.rgb[0, row[0], col[0]], QUADRANTS[r, c] / 255.0, atol=TOL)


def test_srgb_round_trip():
    x = np.linspace(0, 1, 1001, dtype=np.float32)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-5)
    assert srgb_to_linear(np.float32(0.5)) == pytest.approx(0.21404, abs=1e-4)


def test_uv_texture_glb_renders_texels_at_their_pixels(tmp_path):
    img = Image.fromarray(QUADRANT_TEXTURE)
    plane = quad_plane(lambda uv: trimesh.visual.TextureVisuals(
        uv=uv, material=PBR(baseColorTexture=img, baseColorFactor=[255, 255, 255, 255])))
    path = tmp_path / "plane.glb"
    plane.export(path)
    asset = load_asset(path)
    assert len(asset.textures) == 1 and (asset.face_texture == 0).all()
    rig = front_rig()
    expect_quadrants(render(asset, rig), rig)


def test_obj_mtl_texture_renders_texels_at_their_pixels(tmp_path):
    img = Image.fromarray(QUADRANT_TEXTURE)
    plane = quad_plane(lambda uv: trimesh.visual.TextureVisuals(
        uv=uv, material=trimesh.visual.material.SimpleMaterial(image=img)))
    folder = tmp_path / "obj"
    folder.mkdir()
    plane.export(folder / "plane.obj")
    assert any(p.suffix == ".mtl" for p in folder.iterdir())  # OBJ + MTL + PNG on disk
    asset = load_asset(folder / "plane.obj")
    assert len(asset.textures) == 1
    rig = front_rig()
    expect_quadrants(render(asset, rig), rig)


def two_colour_box(texture: Image.Image, factor=(255, 255, 255, 255)) -> trimesh.Trimesh:
    """A box with unshared vertices: the +Z face maps to the texture's left texel, the rest to the right."""
    box = trimesh.creation.box(extents=(1.0, 0.8, 0.6))
    v = box.vertices[box.faces].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    front = np.repeat(box.face_normals[:, 2] > 0.5, 3)
    uv = np.where(front[:, None], [0.25, 0.5], [0.75, 0.5])
    return trimesh.Trimesh(v, f, process=False, visual=trimesh.visual.TextureVisuals(
        uv=uv, material=PBR(baseColorTexture=texture, baseColorFactor=list(factor))))


def test_box_with_two_colour_texture(tmp_path):
    left, right = (210, 40, 90), (30, 120, 230)
    tex = Image.fromarray(np.array([[left, right]], dtype=np.uint8))
    path = tmp_path / "box.glb"
    two_colour_box(tex).export(path)
    asset = load_asset(path)
    rig = Rig("t", tuple(Camera.orbit(a, 25.0, 40.0, 2.5, 48, 48) for a in (0, 90, 30)))
    views = render(asset, rig)
    hit = views.silhouette
    front = hit & (views.normal[..., 2] > 0.99)
    assert front[0].sum() > 200 and front[2].sum() > 100 and not front[1].any()
    np.testing.assert_allclose(views.rgb[front], np.broadcast_to(np.array(left) / 255, (front.sum(), 3)), atol=TOL)
    other = hit & ~front
    np.testing.assert_allclose(views.rgb[other], np.broadcast_to(np.array(right) / 255, (other.sum(), 3)), atol=TOL)


def test_pbr_texture_times_base_colour_factor(tmp_path):
    """glTF multiplies the (sRGB-decoded) texture by the linear baseColorFactor."""
    left = (200, 200, 200)
    tex = Image.fromarray(np.array([[left, left]], dtype=np.uint8))
    path = tmp_path / "box.glb"
    two_colour_box(tex, factor=(255, 128, 64, 255)).export(path)
    views = render(load_asset(path), front_rig(48, elevation=20))
    lin = srgb_to_linear(np.array(left) / 255.0) * np.array([255, 128, 64]) / 255.0
    hit = views.silhouette[0]
    np.testing.assert_allclose(views.rgb[0][hit], np.broadcast_to(linear_to_srgb(lin), (hit.sum(), 3)), atol=TOL)


def test_pbr_base_colour_factor_is_linear(tmp_path):
    box = trimesh.creation.box(extents=(1.0, 0.7, 0.5))
    box.visual = trimesh.visual.TextureVisuals(material=PBR(baseColorFactor=[128, 64, 32, 255]))
    path = tmp_path / "factor.glb"
    box.export(path)
    views = render(load_asset(path), front_rig(48, 30, 20))
    hit = views.silhouette[0]
    expected = linear_to_srgb(np.array([128, 64, 32]) / 255.0)
    assert hit.sum() > 300
    np.testing.assert_allclose(views.rgb[0][hit], np.broadcast_to(expected, (hit.sum(), 3)), atol=TOL)


def test_vertex_colours_glb_linear_ply_srgb(tmp_path):
    """glTF's COLOR_0 is linear (by the spec); PLY colours are sRGB: each renders accordingly."""
    box = trimesh.creation.box(extents=(1.0, 0.7, 0.5))
    rgb = np.array([200, 100, 50])
    box.visual.vertex_colors = [*rgb, 255]
    box.export(tmp_path / "vc.glb")
    box.export(tmp_path / "vc.ply")
    rig = front_rig(48, 30, 20)
    glb = render(load_asset(tmp_path / "vc.glb"), rig)
    ply = render(load_asset(tmp_path / "vc.ply"), rig)
    hit = glb.silhouette[0]
    np.testing.assert_allclose(glb.rgb[0][hit], np.broadcast_to(linear_to_srgb(rgb / 255), (hit.sum(), 3)), atol=TOL)
    np.testing.assert_allclose(ply.rgb[0][hit], np.broadcast_to(rgb / 255, (hit.sum(), 3)), atol=TOL)


def test_vertex_colours_interpolate_across_a_face():
    """Per-vertex colours are interpolated barycentrically (in linear light)."""
    v = np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], dtype=np.float64)
    tri = trimesh.Trimesh(v, [[0, 1, 2]], process=False)
    tri.visual = trimesh.visual.ColorVisuals(tri, vertex_colors=[[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255]])
    asset = asset_from_parts([Part("t", tri)])  # in memory: colours read as glTF (linear)
    bary = np.array([[1, 0, 0], [0, 1, 0], [0.2, 0.3, 0.5], [1 / 3, 1 / 3, 1 / 3]], dtype=np.float32)
    got = asset.sample_color(np.zeros(4, dtype=np.int64), bary)
    np.testing.assert_allclose(got, linear_to_srgb(bary), atol=1e-6)


def test_uncoloured_mesh_gets_default_albedo():
    asset = asset_from_parts([Part("b", trimesh.creation.box())])
    views = render(asset, front_rig(32, 20, 20))
    hit = views.silhouette[0]
    np.testing.assert_allclose(views.rgb[0][hit], DEFAULT_ALBEDO, atol=1e-5)


def test_scene_with_node_transforms_is_flattened(tmp_path):
    """Nodes (nested, rotated, scaled, instanced) become parts with the world transform applied."""
    box = trimesh.creation.box(extents=(0.4, 0.2, 0.3))
    cone = trimesh.creation.cone(radius=0.2, height=0.5, sections=12)
    ta = trimesh.transformations.compose_matrix(translate=[1.0, 0.0, 0.0], angles=[0.3, 0.2, 0.1])
    tb = trimesh.transformations.compose_matrix(scale=[2.0, 2.0, 2.0], translate=[0.0, 0.5, -0.2])
    tc = trimesh.transformations.compose_matrix(translate=[0.0, 0.0, 0.7], angles=[0.0, 1.0, 0.0])
    scene = trimesh.Scene()
    scene.add_geometry(box, node_name="a", geom_name="box", transform=ta)
    scene.add_geometry(cone, node_name="b", geom_name="cone", transform=tb)
    scene.add_geometry(box, node_name="c", geom_name="box2", transform=tc, parent_node_name="b")  # nested
    path = tmp_path / "scene.glb"
    scene.export(path)
    asset = load_asset(path)
    assert sorted(asset.part_names) == ["a", "b", "c"]
    parts = {p.name: p.mesh for p in asset.parts}
    expected = {"a": trimesh.transform_points(box.vertices, ta),
                "b": trimesh.transform_points(cone.vertices, tb),
                "c": trimesh.transform_points(box.vertices, tb @ tc)}
    for name, verts in expected.items():
        np.testing.assert_allclose(parts[name].vertices, verts, atol=1e-6)  # GLB stores float32
    # the concatenated unit-frame surface is the parts, in order, through the frame
    all_input = np.concatenate([p.mesh.vertices for p in asset.parts])
    np.testing.assert_allclose(asset.vertices, asset.frame.to_unit(all_input), atol=1e-12)
    counts = [len(p.mesh.faces) for p in asset.parts]
    np.testing.assert_array_equal(asset.face_part, np.repeat(np.arange(3), counts))


def test_frame_fit_puts_the_bbox_in_the_unit_cube():
    rng = np.random.default_rng(0)
    for _ in range(5):
        pts = rng.normal(size=(200, 3)) * rng.uniform(0.01, 100, 3) + rng.uniform(-50, 50, 3)
        frame = Frame.fit(pts)
        u = frame.to_unit(pts)
        lo, hi = u.min(axis=0), u.max(axis=0)
        np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
        assert (hi - lo).max() == pytest.approx(1.0, abs=1e-12)
        assert lo.min() >= -0.5 - 1e-12 and hi.max() <= 0.5 + 1e-12
        np.testing.assert_allclose(frame.from_unit(u), pts, rtol=1e-12, atol=1e-12 * np.abs(pts).max())
        m = frame.matrix
        np.testing.assert_allclose(trimesh.transform_points(pts, m), u, atol=1e-12)
        back = Frame.from_json(frame.to_json())
        np.testing.assert_array_equal(back.center, frame.center)
        assert back.scale == frame.scale


def test_asset_frame_override_keeps_another_meshes_frame():
    big = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    small = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    a = asset_from_parts([Part("big", big)])
    b = asset_from_parts([Part("small", small)], frame=a.frame)
    assert b.frame is a.frame
    np.testing.assert_allclose(np.abs(b.vertices).max(), 0.125)


@pytest.mark.parametrize("path", [CHARACTER, DUCK, COW, BUNDLED / "kenney-space" / "alien.glb",
                                  BUNDLED / "robot" / "RobotExpressive.glb",
                                  BUNDLED / "kenney-racing" / "vehicle-truck-green.glb"],
                         ids=lambda p: p.name)
def test_bundled_meshes_load_into_the_unit_frame(path):
    before = sha(path)
    asset = load_asset(path)
    assert sha(path) == before  # loading never writes
    lo, hi = asset.vertices.min(axis=0), asset.vertices.max(axis=0)
    assert (hi - lo).max() == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)
    assert asset.radius <= np.sqrt(3) / 2 + 1e-9
    assert len(asset.faces) == len(asset.face_part) == len(asset.corner_color) == len(asset.face_texture)
    assert asset.faces.min() >= 0 and asset.faces.max() < len(asset.vertices)
    assert sum(len(p.mesh.faces) for p in asset.parts) == len(asset.faces)


def test_bundled_textured_meshes_render_their_texture():
    """Spot (OBJ + MTL) and the duck (GLB) have textures; their renders show the texture's colours."""
    for path in (COW, DUCK):
        asset = load_asset(path)
        assert len(asset.textures) >= 1 and (asset.face_texture >= 0).all()
        views = render(asset, front_rig(64, 30, 15))
        rgb = views.rgb[0][views.silhouette[0]]
        assert len(rgb) > 500
        assert rgb.std(axis=0).max() > 0.03  # not a flat default grey
        assert not np.allclose(rgb, DEFAULT_ALBEDO, atol=0.02)


def test_character_parts_keep_their_names():
    asset = load_asset(CHARACTER)
    assert set(asset.part_names) == {"torso", "antenna", "arm-right", "arm-left", "leg-right", "leg-left"}


# ---------------------------------------------------------------------------------------------- errors
def one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert msg and "\n" not in msg, f"not a one-line message: {msg!r}"
    return msg


def test_missing_file(tmp_path):
    with pytest.raises(MeshError) as e:
        load_asset(tmp_path / "nope.glb")
    assert "not found" in one_line(e) and "nope.glb" in one_line(e)


def test_unsupported_suffix(tmp_path):
    p = tmp_path / "model.fbx"
    p.write_text("not a mesh")
    with pytest.raises(MeshError) as e:
        load_asset(p)
    assert "unsupported" in one_line(e) and ".fbx" in one_line(e) and ".glb" in one_line(e)


@pytest.mark.parametrize("name, data, why", [
    ("bad.glb", b"glTF\x02\x00\x00\x00" + b"\x17garbage" * 20, "is truncated"),
    ("bad.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n", "cannot read"),
    ("noise.glb", bytes(range(256)) * 8, "is not a GLB file")])
def test_corrupt_file(tmp_path, name, data, why):
    p = tmp_path / name
    p.write_bytes(data)
    before = sha(p)
    with pytest.raises(MeshError) as e:
        load_asset(p)
    assert why in one_line(e) and name in one_line(e)
    assert sha(p) == before


@pytest.mark.parametrize("text", ["", "# nothing\n", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"], ids=["empty", "comment", "points"])
def test_empty_mesh(tmp_path, text):
    p = tmp_path / "empty.obj"
    p.write_text(text)
    with pytest.raises(MeshError) as e:
        load_asset(p)
    assert ("is empty (0 bytes)" if not text else "no triangles") in one_line(e) and "empty.obj" in one_line(e)


def test_nan_vertices(tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n")
    with pytest.raises(MeshError) as e:
        load_asset(p)
    assert "NaN" in one_line(e) and "nan.obj" in one_line(e)


def test_nan_vertices_in_memory():
    m = trimesh.creation.box()
    m.vertices[3] = [np.inf, 0, 0]
    with pytest.raises(MeshError, match="NaN or infinite"):
        asset_from_parts([Part("b", m)])


def test_zero_extent_mesh_is_a_mesh_error(tmp_path):
    """A mesh whose vertices all coincide is unusable: a one-line MeshError naming the file."""
    p = tmp_path / "point.obj"
    p.write_text("v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n")
    with pytest.raises(MeshError) as e:
        load_asset(p)
    assert "point.obj" in one_line(e)


def test_face_indices_out_of_range():
    m = trimesh.Trimesh(np.eye(3), [[0, 1, 5]], process=False, validate=False)
    with pytest.raises(MeshError, match="face indices"):
        asset_from_parts([Part("b", m)])


def test_load_leaves_the_input_file_unchanged(tmp_path):
    box = trimesh.creation.box()
    box.visual.vertex_colors = [10, 20, 30, 255]
    for suffix in (".glb", ".obj", ".ply"):
        p = tmp_path / f"in{suffix}"
        box.export(p)
        before, mtime = sha(p), p.stat().st_mtime_ns
        load_asset(p)
        assert sha(p) == before and p.stat().st_mtime_ns == mtime
    assert sorted(q.name for q in tmp_path.iterdir()) == ["in.glb", "in.obj", "in.ply"]  # nothing written


# ---------------------------------------------------------------------------------------------- writing
def test_write_scene_round_trip_keeps_geometry_and_colours(tmp_path):
    srgb = np.array([[0.8, 0.4, 0.2]] * 8, dtype=np.float32)
    box = trimesh.creation.box(extents=(1.0, 0.5, 0.25))
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=vertex_colors_for_gltf(srgb))
    out = tmp_path / "sub" / "out.glb"
    write_scene({"box": box}, out)
    assert sorted(p.name for p in out.parent.iterdir()) == ["out.glb"]  # no partial file left
    back = load_asset(out)
    np.testing.assert_allclose(back.parts[0].mesh.vertices, box.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.parts[0].mesh.faces, box.faces)
    views = render(back, front_rig(32, 30, 20))
    hit = views.silhouette[0]
    np.testing.assert_allclose(views.rgb[0][hit], np.broadcast_to(srgb[0], (hit.sum(), 3)), atol=2 * TOL)


def test_write_scene_errors(tmp_path):
    with pytest.raises(MeshError, match="unsupported output format"):
        write_scene({"b": trimesh.creation.box()}, tmp_path / "x.fbx")
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(MeshError, match="no triangles"):
        write_scene({"e": empty}, tmp_path / "x.glb")
    assert list(tmp_path.iterdir()) == []


def test_unit_frame_maps_back_to_the_parts_exactly():
    """The processing surface is the parts' own vertices through the Frame, nothing else: mapping it
    back gives the input's coordinates to float64 rounding, part after part, faces unchanged."""
    a = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    b = trimesh.creation.icosphere(1)
    b.apply_translation([5.0, -1.0, 3.0])
    asset = asset_from_parts([Part("a", a), Part("b", b)])
    back = asset.frame.from_unit(asset.vertices)
    np.testing.assert_allclose(back, np.concatenate([a.vertices, b.vertices]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(asset.faces, np.concatenate([a.faces, b.faces + len(a.vertices)]))
    np.testing.assert_array_equal(asset.face_part, np.repeat([0, 1], [len(a.faces), len(b.faces)]))
    assert np.abs(asset.vertices).max() == pytest.approx(0.5)  # largest extent 1, centred


def test_skinned_parts_load_where_their_skin_puts_them_at_rest():
    """The robot's hands are skinned: the glTF spec ignores a skinned mesh's node transform, so they are
    placed by their skin (as Blender and three.js show them), not where trimesh's scene graph puts them."""
    from preditor3d.document import read_document, scene_meshes

    robot = BUNDLED / "robot" / "RobotExpressive.glb"
    asset = load_asset(robot)
    posed = scene_meshes(read_document(robot))
    raw = trimesh.load(robot, force="scene", process=False)
    for name in ("HandR_1", "HandL_2"):
        part = asset.parts[asset.part_names.index(name)].mesh
        same = [m for m in posed if len(m.vertices) == len(part.vertices)]
        assert min(np.abs(m.vertices - part.vertices).max() for m in same) < 1e-6
        node_placed = raw.geometry[raw.graph[name][1]].copy().apply_transform(raw.graph[name][0])
        assert np.abs(node_placed.vertices - part.vertices).max() > 0.1  # where trimesh alone puts it


def test_vertex_colours_next_to_a_material_survive_loading(tmp_path):
    """A glTF primitive with COLOR_0 and a PBR material (how the patch is written) reads back with its
    vertex colours (trimesh's copy of a textured visual drops them)."""
    import pygltflib

    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    idx = np.array([0, 1, 2, 0, 2, 3, 0, 3, 1, 1, 3, 2], np.uint16)
    col = np.tile(np.array([[1.0, 0.2, 0.0, 1.0]], np.float32), (4, 1))  # linear orange
    blob = pos.tobytes() + col.tobytes() + idx.tobytes()
    g = pygltflib.GLTF2(
        scene=0, scenes=[pygltflib.Scene(nodes=[0])], nodes=[pygltflib.Node(mesh=0, name="tet")],
        meshes=[pygltflib.Mesh(primitives=[pygltflib.Primitive(
            attributes=pygltflib.Attributes(POSITION=0, COLOR_0=1), indices=2, material=0)])],
        materials=[pygltflib.Material(pbrMetallicRoughness=pygltflib.PbrMetallicRoughness(
            baseColorFactor=[1, 1, 1, 1], metallicFactor=0.0, roughnessFactor=1.0))],
        buffers=[pygltflib.Buffer(byteLength=len(blob))],
        bufferViews=[pygltflib.BufferView(buffer=0, byteOffset=0, byteLength=48),
                     pygltflib.BufferView(buffer=0, byteOffset=48, byteLength=64),
                     pygltflib.BufferView(buffer=0, byteOffset=112, byteLength=24)],
        accessors=[pygltflib.Accessor(bufferView=0, componentType=5126, count=4, type="VEC3",
                                      min=[0, 0, 0], max=[1, 1, 1]),
                   pygltflib.Accessor(bufferView=1, componentType=5126, count=4, type="VEC4"),
                   pygltflib.Accessor(bufferView=2, componentType=5123, count=12, type="SCALAR")])
    g.set_binary_blob(blob)
    path = tmp_path / "tet.glb"
    g.save_binary(str(path))
    asset = load_asset(path)
    rgb = asset.sample_color(np.arange(4), np.full((4, 3), 1 / 3))
    np.testing.assert_allclose(rgb, np.tile(linear_to_srgb(np.array([1.0, 0.2, 0.0])), (4, 1)), atol=2e-3)
