"""Curved shapes added on top of bundled meshes (preditor3d.gtedit.shapes): closed shapes resting on the
mesh, written as ordinary case folders; the standard set is untouched."""

import json

import numpy as np
import pytest

from preditor3d.asset import load_asset
from preditor3d.gtedit import LAYOUT, load_case, make_case
from preditor3d.gtedit.shapes import CURVED, curved_mesh, make_shape_cases


@pytest.mark.parametrize("shape", list(CURVED))
def test_curved_meshes_are_closed_and_fill_the_unit_box(shape):
    m = curved_mesh(shape)
    assert m.is_watertight and m.volume > 0  # outward faces
    np.testing.assert_allclose(m.vertices.min(0), -0.5, atol=1e-9)
    np.testing.assert_allclose(m.vertices.max(0), 0.5, atol=1e-9)


def test_a_torus_case_rests_on_the_truck(tmp_path):
    info = make_shape_cases(tmp_path, meshes=["truck"], shapes=("torus",), size=64)[0]
    case = load_case(info.dir)
    assert case.dir.name == "truck-add-torus" and case.info.kind == "add"
    for rel in LAYOUT.values():
        assert (case.dir / rel).exists(), rel
    data = json.loads((case.dir / "case.json").read_text())
    assert data["edit"]["shape"] == "torus" and data["edit"]["curved"] is True
    assert "torus on top" in case.info.target_prompt and case.info.new_parts == ("added-torus",)
    original = load_asset(case.original_path)
    edited = load_asset(case.edited_path, frame=original.frame)
    assert len(edited.faces) > len(original.faces)
    lo, hi = np.asarray(case.info.region_bbox_unit)
    assert np.all(lo > -0.5) and np.all(hi < 0.5)  # inside the unit cube of the original
    assert hi[1] > original.vertices[:, 1].max() - 0.05  # on top


def test_shape_needs_an_add_and_a_known_shape(tmp_path):
    with pytest.raises(ValueError, match="only used by an 'add'"):
        make_case("truck", "remove", tmp_path / "x", shape="sphere")
    with pytest.raises(ValueError, match="shapes must be"):
        make_shape_cases(tmp_path, shapes=("cube",))
