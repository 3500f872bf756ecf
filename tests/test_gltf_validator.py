"""Output documents pass the Khronos glTF validator with 0 errors: the rigged robot (skins, animations,
morph targets kept; a skinned, textured patch), the character (textured patch), a vertex-coloured
patch and a .gltf + .bin output. Skips, with the reason, where node or the validator package is missing
(tests/js: ``npm ci --prefix tests/js``)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import CHARACTER, JS
from test_document import ROBOT, notch_edit

from preditor3d.document import write_result
from preditor3d.extract import ExtractConfig


@pytest.fixture(scope="module")
def validate():
    node = shutil.which("node")
    if node is None:
        pytest.skip("the Khronos glTF validator needs node on PATH (not found)")
    if not (JS / "node_modules" / "gltf-validator").is_dir():
        pytest.skip("the npm package gltf-validator is not installed (run: npm ci --prefix tests/js)")

    def run(paths: list[Path]) -> list[dict]:
        done = subprocess.run([node, str(JS / "validate.js"), *map(str, paths)], capture_output=True, text=True,
                              timeout=120)
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout)

    return run


def _errors(report: dict) -> list[str]:
    return [f"{m['code']} at {m.get('pointer')}: {m['message']}" for m in report["issues"]["messages"]
            if m["severity"] == 0]


def test_edited_documents_have_no_validator_errors(validate, tmp_path):
    outs = []
    asset, meshes = notch_edit(ROBOT, "Head_3")
    outs += write_result(asset, meshes, tmp_path / "robot.glb")
    asset, meshes = notch_edit(ROBOT, "HandR_1", resolution=64, size=6, on_surface=True)
    outs += write_result(asset, meshes, tmp_path / "robot-hand.glb")
    asset, meshes = notch_edit(CHARACTER, "antenna")
    outs += write_result(asset, meshes, tmp_path / "character.glb")
    asset, meshes = notch_edit(CHARACTER, "antenna", config=ExtractConfig(patch_colors="vertex", seamless=True, simplify=True))
    outs += write_result(asset, meshes, tmp_path / "character-vertex.gltf")
    reports = validate([p for p in outs if p.suffix in (".glb", ".gltf")])
    assert len(reports) == 4
    for report in reports:
        assert report["issues"]["numErrors"] == 0, _errors(report)
    robot = reports[0]["info"]
    assert robot["animationCount"] == 14 and robot["hasMorphTargets"] and robot["materialCount"] == 4
    assert robot["hasSkins"] and robot["hasTextures"]


def test_the_input_documents_warnings_are_not_made_worse(validate, tmp_path):
    """The edit adds no warning kind the input did not have (unused data it replaced is only info)."""
    asset, meshes = notch_edit(ROBOT, "Head_3")
    out = write_result(asset, meshes, tmp_path / "robot.glb")
    before, after = validate([ROBOT, out[0]])
    kinds = lambda r: {m["code"] for m in r["issues"]["messages"] if m["severity"] <= 1}  # noqa: E731
    assert kinds(after) <= kinds(before)
