"""The artist's table (:mod:`preditor3d.evaluate.output`): one row per written edit, measured on the file."""

from __future__ import annotations

import pytest

from preditor3d.evaluate.output import (
    blender_check,
    output_row,
    output_table,
    validator_errors,
)
from preditor3d.extract import ExtractConfig
from preditor3d.gtedit import load_case, make_cases


@pytest.fixture(scope="module")
def row(tmp_path_factory):
    root = tmp_path_factory.mktemp("out")
    info = make_cases(root / "cases", meshes=["character"], kinds=("replace",))[0]
    case = load_case(info.dir)
    return output_row(info.dir.name, case, case.original_path, root / "written", 48,
                      extract=ExtractConfig(seamless=True)), root


def test_a_row_counts_what_the_written_file_holds(row):
    r, root = row
    assert r["case"] == "character-replace" and (root / "written" / "character-replace.glb").is_file()
    assert r["input faces"] == 550 and r["old part faces"] > 0
    assert 0 < r["kept identical %"] < 100 and r["split"] >= 0
    assert isinstance(r["added"], int) and isinstance(r["added (file)"], int) and r["open in"] >= 0
    patch, decoded = (int(x) for x in r["patch / decoded"].split(" / "))
    assert patch > 0 and decoded > 0
    assert r["validator errors"] in (0, "-")  # 0 errors wherever the validator is installed
    assert r["skins / anims"] == "0->0 / 0->0"


def test_the_table_has_a_column_per_key_and_a_line_per_row(row):
    r, _ = row
    lines = output_table([r, r]).splitlines()
    assert len(lines) == 4 and lines[0].count("|") == len(r) + 1
    assert output_table([]) == "No cases."


def test_tools_that_are_missing_or_files_without_a_patch_are_said_plainly(row, tmp_path):
    _, root = row
    from conftest import CHARACTER

    assert validator_errors(CHARACTER) in (0, "-")
    assert blender_check(CHARACTER) in ("no patch", "no bpy")
    assert blender_check(root / "written" / "character-replace.glb").startswith(("static", "no bpy"))
