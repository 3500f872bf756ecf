"""Our GTR (``preditor3d.reconstruct.gtr``) against the official implementation, on the same tiny random
weights: prints the largest absolute difference of each stage.

The official code is not part of this project: fetch ``snap-research/snap_gtr`` yourself and pass its
folder. Its Python dependencies that are missing here (einops, loguru, jaxtyping: pure Python) can be put in
a folder given by ``--deps`` (``pip install --target DIR einops loguru termcolor jaxtyping``); imports it
needs only for training or rendering (xformers, nvdiffrast, diso, torchmetrics, lpips, torchvision,
mcubes, imageio) are replaced by empty stand-ins, except ``xformers.ops.memory_efficient_attention``,
replaced by the same attention written with ``scaled_dot_product_attention`` (softmax(q·kᵀ/√d)·v).

    .venv/bin/python benchmarks/compare_gtr_reference.py --official /tmp/gtr_ref --deps /tmp/gtr_ref/deps

Stages compared: cameras (official ``prepare_mv.get_cam_pose`` + ``get_c2w_opencv`` for our rig's angles
vs :func:`gtr_cameras`); the 10-channel input and the triplanes (official ``MeshGen._gen_triplane`` with
``GeneratorV3`` vs :func:`gtr_inputs` + :class:`TriplaneGenerator`); density and colour at random points
(official ``BaseNeRF.get_point_density_color`` vs :class:`TriplaneVolume`); the marching-cubes input on
GTR's grid (official ``-(density − 10)`` at its grid points vs our decoders' density there).
"""

from __future__ import annotations

import argparse
import importlib.abc
import importlib.machinery
import sys
import types
from pathlib import Path

import numpy as np

STUBBED = ("xformers", "nvdiffrast", "diso", "torchmetrics", "lpips", "torchvision", "mcubes", "imageio",
           "open3d", "plotly", "rembg", "kaolin")


class _Anything(types.ModuleType):
    """A stand-in module: every attribute is a class that accepts any arguments (never called here)."""

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return type(name, (), {"__init__": lambda self, *a, **k: None})


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path, target=None):
        if fullname.split(".")[0] in STUBBED:
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _Anything(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module):
        if module.__name__ == "xformers.ops":
            import torch

            def memory_efficient_attention(q, k, v, attn_bias=None, op=None):  # (B, n, d) each
                return torch.nn.functional.scaled_dot_product_attention(q, k, v)

            module.memory_efficient_attention = memory_efficient_attention


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--official", required=True, help="folder of the official snap_gtr code")
    ap.add_argument("--deps", help="folder with einops, loguru, jaxtyping (pip --target)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sys.path.insert(0, str(Path(args.official).resolve()))
    if args.deps:
        sys.path.insert(1, str(Path(args.deps).resolve()))
    sys.meta_path.insert(0, _StubFinder())

    import torch

    from preditor3d.cameras import four_view_rig
    from preditor3d.reconstruct.gtr.cameras import gtr_cameras, gtr_inputs
    from preditor3d.reconstruct.gtr.loading import build
    from preditor3d.reconstruct.gtr.model import GTRConfig
    from preditor3d.reconstruct.gtr.reconstructor import TriplaneVolume
    from preditor3d.types import Views

    from models.base_nerf import BaseNeRF, BaseNeRFModelConfig  # official
    from models.transformers.generator_v3 import GeneratorV3, ModelConfig  # official
    from scripts.prepare_mv import get_c2w_opencv, get_cam_pose  # official
    from systems.MeshGen import MeshGen  # official

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    rows: list[tuple[str, float, str]] = []

    # --- a tiny GTR of the real architecture (official config keys), the same random weights in both --
    tiny = GTRConfig(plane_resolution=4, out_channels=8, model_channels=64, num_layers=2, num_heads=4,
                     head_channels=16, upsample_factor=4, field_width=32, image_size=128)
    ours_g, ours_f = build(tiny)
    off_g = GeneratorV3(ModelConfig(in_channels=10, plane_resolution=4, out_channels=8, patch_size=16,
                                    model_channels=64, num_layers=2, num_heads=4, num_head_channels=16,
                                    dropout=0.0, gradient_checkpointing=False, upsample_factor=4,
                                    img_token_normalization=True))
    off_f = BaseNeRF(BaseNeRFModelConfig(
        num_samples_per_ray=16, background_color="white", apply_ray_mask=True, decoder_type="TriPlaneDecoder",
        decoder_args={"field_type": "SeparateField", "field_args": {
            "in_dim": 24, "num_layers_sigma": 3, "num_layers_color": 4, "layer_width": 32,
            "sigma_activation": "softplus", "activation": "gelu"}},
        loss_coefficients={"loss_rgb": 1.0}), device="cpu")
    with torch.no_grad():  # random weights with some spread, then the same in both
        for p in list(ours_g.parameters()) + list(ours_f.parameters()):
            p.copy_(torch.randn_like(p) * (0.5 if p.ndim > 1 else 0.1) / max(1, p.shape[-1]) ** 0.5 * 2)
    off_g.load_state_dict(ours_g.state_dict(), strict=True)
    off_f.load_state_dict(ours_f.state_dict(), strict=True)
    off_g.eval(), off_f.eval(), ours_g.eval(), ours_f.eval()

    # --- cameras: our rig vs GTR's own construction for the same angles and distance -----------------
    rig = four_view_rig(size=64)
    cams = gtr_cameras(rig, size=tiny.image_size)
    official_poses = []
    for cam in rig.cameras:
        eye = get_cam_pose(90.0 - cam.elevation, 90.0 - cam.azimuth, cam.distance * cams.scale)
        official_poses.append(get_c2w_opencv(eye, np.zeros(3)))
    rows.append(("camera-to-world (OpenCV), 4 views", float(np.abs(np.stack(official_poses) - cams.poses).max()),
                 "prepare_mv.get_c2w_opencv"))

    # --- input channels and triplanes ------------------------------------------------------------------
    views = Views(rgb=rng.random((4, 64, 64, 3), dtype=np.float32),
                  alpha=(rng.random((4, 64, 64)) > 0.4).astype(np.float32), rig=rig)
    x, _ = gtr_inputs(views, size=tiny.image_size)
    rgb = torch.from_numpy(x[:, :3].transpose(0, 2, 3, 1).copy())[None]
    mask = torch.from_numpy(x[:, 9:].transpose(0, 2, 3, 1).copy())[None]
    batch = {"cond_imgs": rgb, "cond_masks": mask,
             "cond_intrinsics": torch.from_numpy(cams.intrinsics).float()[None],
             "cond_poses": torch.from_numpy(np.stack(official_poses)).float()[None]}
    captured = {}

    class _Spy(torch.nn.Module):  # records the official input and runs the official generator
        def forward(self, cond_input):
            captured["input"] = cond_input
            return off_g(cond_input)

    host = types.SimpleNamespace(cond_mode="rgba", generator=_Spy())
    with torch.no_grad():
        off_planes = MeshGen._gen_triplane(host, batch)
        our_planes = ours_g(torch.from_numpy(x)[None])
    diff_in = float((captured["input"][0] - torch.from_numpy(x)).abs().max())
    rows.append(("10-channel input (rgb, d, d×o, mask)", diff_in, "MeshGen._gen_triplane"))
    rows.append((f"triplanes {tuple(our_planes.shape[1:])}", float((off_planes - our_planes).abs().max()),
                 "GeneratorV3.forward"))
    rows.append(("  (triplane magnitude, max |T|)", float(off_planes.abs().max()), ""))

    # --- decoders at random points and on GTR's marching-cubes grid ----------------------------------
    vol = TriplaneVolume(our_planes[0], ours_f, cams.scale)
    pts = (rng.random((4096, 3)) * 2.2 - 1.1).astype(np.float32)  # a little beyond the box too
    with torch.no_grad():
        od, oc = off_f.get_point_density_color(torch.from_numpy(pts)[None], off_planes)
    feats = vol.features_at(pts)
    inside = np.all(np.abs(pts) <= 1.0, axis=1)
    dens = vol.decode(feats, pts, "density")
    col = vol.decode(feats, pts, "color")
    rows.append(("density at 4096 points in the box", float(np.abs(od[0, :, 0].numpy() - dens)[inside].max()),
                 "BaseNeRF.get_point_density_color"))
    rows.append(("colour at 4096 points (clipped to [0,1])", float(np.abs(oc[0].clamp(0, 1).numpy() - col).max()),
                 "BaseNeRF.get_point_density_color"))
    res = 24
    lin = torch.linspace(0, 1, res) * 2 - 1  # MCGeometry's grid
    grid = torch.stack(torch.meshgrid(lin, lin, lin, indexing="ij"), -1).view(-1, 3)
    with torch.no_grad():
        off_sdf = -(off_f.get_point_density(grid[None], off_planes)[0, :, 0] - 10.0)
    ours = -(vol.decode(vol.features_at(grid.numpy()), grid.numpy(), "density") - 10.0)
    rows.append((f"marching-cubes input -(ρ − 10) on GTR's {res}³ grid", float(np.abs(off_sdf.numpy() - ours).max()),
                 "MCGeometry.get_geometry_from_density"))

    # --- our grid (unit frame → GTR's world): the sign of our sdf is the official level test ----------
    from preditor3d.reconstruct.gtr.reconstructor import field_from_volume
    from preditor3d.types import GridSpec

    spec = GridSpec.unit(24)
    level = float(np.median(dens[inside]))  # random weights: put the level where the surface is
    vol_l = TriplaneVolume(our_planes[0], ours_f, cams.scale, level=level)
    fld = field_from_volume(vol_l, spec, trunc=2 * spec.voxel_size)
    centres = torch.from_numpy(vol_l.points(spec, tuple(slice(0, 24) for _ in range(3))).astype(np.float32))
    with torch.no_grad():
        off_level = -(off_f.get_point_density(centres[None], off_planes)[0, :, 0] - level).numpy()
    off_level[~np.all(np.abs(centres.numpy()) <= 1.0, axis=1)] = 1.0  # outside GTR's box: empty
    flips = int(np.sum((off_level.reshape(spec.shape) < 0) != (fld.sdf < 0)))
    rows.append((f"inside/outside on our 24³ grid (of {fld.sdf.size}, {int((fld.sdf < 0).sum())} in)", float(flips),
                 "sign of -(ρ − level)"))

    print(f"{'stage':48s} {'max |ours − official|':>22s}  official function")
    for name, value, where in rows:
        print(f"{name:48s} {value:22.3e}  {where}")


if __name__ == "__main__":
    main()
