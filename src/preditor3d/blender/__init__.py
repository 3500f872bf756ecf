"""The Blender add-on: its source (:mod:`preditor3d.blender.addon`, shipped as package data and never
imported here: it needs ``bpy``), the builder of its installable extension zip (:func:`build_addon`,
``preditor3d blender-addon --out preditor3d_blender.zip``), and the bridge it runs (:mod:`.bridge`).

The zip is a Blender ≥ 4.2 extension: ``blender_manifest.toml`` (written here from :data:`MANIFEST`) and
the add-on's ``__init__.py`` at its root; install it with Edit → Preferences → Get Extensions → Install
from Disk, or ``blender --command extension install-file -r user_default preditor3d_blender.zip``.
"""

from __future__ import annotations

import argparse
import zipfile
from collections.abc import Sequence
from pathlib import Path

ADDON_ID = "preditor3d"
ADDON_VERSION = "0.1.0"
ADDON_DIR = Path(__file__).resolve().parent / "addon"
#: The extension manifest (Blender's schema 1.0.0).
MANIFEST = f'''schema_version = "1.0.0"
id = "{ADDON_ID}"
version = "{ADDON_VERSION}"
name = "PrEditor3D"
tagline = "Precise local edits of a mesh from selected faces"
maintainer = "preditor3d developers"
type = "add-on"
tags = ["Mesh", "Modeling"]
blender_version_min = "4.2.0"
license = ["SPDX:MIT"]

[permissions]
files = "Export the selected mesh and import the edited result (temporary files)"
'''


class AddonError(ValueError):
    """The add-on cannot be built where asked (one line)."""


def build_addon(out: str | Path, force: bool = False) -> Path:
    """Write the extension zip ``out`` (atomically: a staged file moved into place); returns its path."""
    from ..safeio import staged_file

    out = Path(out)
    if out.suffix.lower() != ".zip":
        raise AddonError(f"--out must end in .zip (a Blender extension), got {out.name!r}")
    source = ADDON_DIR / "__init__.py"
    if not source.is_file():
        raise AddonError(f"the add-on's source is missing from this installation: {source}")
    stage = staged_file(out, force=force)
    with stage, zipfile.ZipFile(stage.dir / out.name, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("blender_manifest.toml", MANIFEST)
        z.write(source, "__init__.py")
    return out


def add_blender_addon_parser(sub, parents: Sequence[argparse.ArgumentParser] = ()) -> argparse.ArgumentParser:
    """The ``blender-addon`` subcommand (cli.py adds it with its ``common`` and ``writes`` parents)."""
    p = sub.add_parser("blender-addon", parents=list(parents), help="build the Blender add-on (an extension zip)",
                       description="Write the PrEditor3D Blender extension: install the zip in Blender ≥ 4.2 "
                                   "(Preferences → Get Extensions → Install from Disk); its panel is in the "
                                   "3D view's sidebar.")
    p.add_argument("--out", default="preditor3d_blender.zip", help="the zip to write")
    return p


def blender_addon_command(args) -> int:
    """Handler of ``preditor3d blender-addon``."""
    out = build_addon(args.out, force=getattr(args, "force", False))
    print(f"wrote {out}: install it in Blender (Preferences → Get Extensions → Install from Disk)")
    return 0
