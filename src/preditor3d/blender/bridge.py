"""What the Blender add-on runs: ``edit MESH --faces FILE --out OUT (--edited-views DIR | --source S
--target T [--weights W]) [--resolution A] [--mask-dilation PX]`` — the arguments of ``preditor3d edit``
with a face selection, so the add-on's in-process call (:func:`run`) and its subprocess
(``preditor3d edit …``, or ``python -m preditor3d.blender.bridge edit …``) take the same command line.
Errors are one line (exit code 2), outputs staged and moved into place whole."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        raise ValueError(message.replace("\n", " "))


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="preditor3d")
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("edit")
    e.add_argument("mesh")
    e.add_argument("--faces", required=True)
    e.add_argument("--out", required=True)
    e.add_argument("--edited-views")
    e.add_argument("--source")
    e.add_argument("--target")
    e.add_argument("--weights")
    e.add_argument("--resolution", type=int, default=128)
    e.add_argument("--mask-dilation", type=int, default=2)
    e.add_argument("--device", default="cpu")
    e.add_argument("--quiet", action="store_true")
    e.add_argument("--force", action="store_true")
    return p


def edit_selection(mesh: Path, faces: Path, out: Path, edited_views: Path | None = None, source: str | None = None,
                   target: str | None = None, weights: str | None = None, resolution: int = 128,
                   mask_dilation: int = 2, device: str = "cpu", force: bool = False) -> Path:
    """Edit ``mesh`` inside the region of the face selection ``faces`` and write ``out``."""
    from .. import limits
    from ..asset import load_asset
    from ..document import write_result
    from ..config import EditConfig
    from ..edit2d import EDITORS, ProvidedEditor
    from ..pipeline import render_views
    from ..region3d import edit_in_region, load_region
    from ..safeio import iter_files, staged_file
    from ..types import GridSpec
    from ..viewsio import read_views

    limits.check_resolution(resolution)
    if edited_views is None and not (source and target):
        raise ValueError("give --edited-views DIR or both --source and --target")
    stage = staged_file(out, force=force, inputs=[mesh, faces, *(iter_files(edited_views) if edited_views else [])])
    asset = load_asset(mesh)
    region = load_region(asset, GridSpec.unit(resolution), faces=faces)
    views = render_views(asset)
    if edited_views is not None:
        editor = ProvidedEditor(read_views(edited_views, rig=views.rig, frame=asset.frame))
    else:
        editor = EDITORS.create("mvdream", weights=weights, device=device)
    meshes, _ = edit_in_region(asset, region, editor, EditConfig(resolution=resolution, progress=False),
                               views=views, dilation=mask_dilation, source=source or "", target=target or "")
    with stage:
        write_result(asset, meshes, stage.dir / out.name)
    return out


def run(argv: list[str]) -> tuple[int, str]:
    """Run one command line; (0, the output path) or (2, one line saying what is wrong)."""
    try:
        a = parser().parse_args(argv)
        out = edit_selection(Path(a.mesh), Path(a.faces), Path(a.out),
                             Path(a.edited_views) if a.edited_views else None, a.source, a.target, a.weights,
                             a.resolution, a.mask_dilation, a.device, a.force)
        return 0, str(out)
    except (ValueError, RuntimeError, OSError) as exc:  # MeshError, RegionError, MissingWeightsError, …
        text = " ".join(str(exc).split()) or type(exc).__name__
        return EXIT_USAGE, text


def main(argv: list[str] | None = None) -> int:
    code, message = run(sys.argv[1:] if argv is None else argv)
    print(message if code == 0 else f"preditor3d: error: {message}", file=sys.stdout if code == 0 else sys.stderr)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
