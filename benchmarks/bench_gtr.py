"""Seconds and memory of the ``gtr`` stages with a random-initialised GTR of the released size (no weights
needed): views → triplanes (the generator; ``--layers`` fewer than 24 to estimate on a slow CPU, the time
scales with the layer count), triplanes → grid (density, signed distance, colour on GridSpec.unit(A)), and
the feature-space merge of a cubic region (V in its box only).

    .venv/bin/python benchmarks/bench_gtr.py --resolution 128 --layers 2 --region 0.3
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--resolution", type=int, nargs="+", default=[128])
    ap.add_argument("--layers", type=int, default=24, help="transformer blocks to build (24 = the release)")
    ap.add_argument("--region", type=float, default=0.3, help="side of the merged cube, unit-frame units")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    import torch

    from preditor3d.cameras import four_view_rig
    from preditor3d.merge import MergeConfig
    from preditor3d.merge.features import merge_features
    from preditor3d.reconstruct.gtr import GTRReconstructor
    from preditor3d.reconstruct.gtr.loading import build
    from preditor3d.reconstruct.gtr.model import GTRConfig
    from preditor3d.reconstruct.gtr.reconstructor import TriplaneVolume, field_from_volume
    from preditor3d.types import GridSpec, Mask3D, Views

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    generator, field = build(GTRConfig(num_layers=args.layers))
    rng = np.random.default_rng(0)
    rig = four_view_rig(size=256)
    views = Views(rgb=rng.random((4, 256, 256, 3), dtype=np.float32), alpha=np.ones((4, 256, 256), np.float32),
                  rig=rig)
    rec = GTRReconstructor(generator=generator, field=field)
    rows = []
    t = time.perf_counter()
    planes, cams = rec.triplanes(views)
    rows.append((f"views → triplanes {tuple(planes.shape)}, {args.layers} of 24 layers", time.perf_counter() - t, ""))
    vol = TriplaneVolume(planes, field, cams.scale)
    # random planes decode to a uniform density; put the level at its median so the band is realistic
    pts = vol.points(GridSpec.unit(32), tuple(slice(0, 32) for _ in range(3)))
    level = float(np.median(vol.decode(vol.features_at(pts), pts, "density")))
    vol = TriplaneVolume(planes, field, cams.scale, level=level)
    for a in args.resolution:
        spec = GridSpec.unit(a)
        t = time.perf_counter()
        f_i = field_from_volume(vol, spec, trunc=2 * spec.voxel_size)
        dt = time.perf_counter() - t
        rows.append((f"triplanes → field on {a}³ ({(np.abs(f_i.sdf) < f_i.trunc).mean():.0%} in band)", dt, ""))
        f_e = field_from_volume(vol, spec, trunc=2 * spec.voxel_size)
        c = a // 2
        r = max(1, int(args.region / spec.voxel_size / 2))
        m = np.zeros(spec.shape, bool)
        m[c - r:c + r, c - r:c + r, c - r:c + r] = True
        t = time.perf_counter()
        merged, written = merge_features(f_i, f_e, Mask3D(spec, m), Mask3D(spec, m), MergeConfig())
        dt = time.perf_counter() - t
        box = merged.box
        side = box[0].stop - box[0].start + 2
        rows.append((f"feature merge, region {2 * r}³ voxels (V on {side}³ × 120 float32 = "
                     f"{side ** 3 * 120 * 4 / 2 ** 20:.0f} MiB)", dt, ""))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    print(f"{'stage':78s} {'seconds':>8s}")
    for name, sec, _ in rows:
        print(f"{name:78s} {sec:8.2f}")
    print(f"peak resident memory of the process: {peak:.2f} GiB ({args.threads} threads)")


if __name__ == "__main__":
    main()
