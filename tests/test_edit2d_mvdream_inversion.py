"""Edit-friendly DDPM inversion on diffusers' DDIMScheduler: the schedule, the step, exact reproduction."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

from preditor3d.edit2d.mvdream.inversion import (  # noqa: E402
    NoiseSchedule, draw_noise, invert, noisy_latents, sample,
)
from preditor3d.edit2d.mvdream.loading import MVDREAM_SCHEDULER_CONFIG  # noqa: E402
from preditor3d.edit2d.mvdream.pipeline import MVDreamEditConfig, MVDreamEditor, with_config  # noqa: E402
from preditor3d.edit2d.mvdream.testing import MVDREAM_SCHEDULER, synthetic_views, tiny_components  # noqa: E402

torch.set_num_threads(1)

#: The configs the editor meets: the diffusers port's scheduler_config.json (as published), the defaults
#: used for the original .pt, and SD 2.1 base's PNDM config (what an original-.pt user's parts folder holds).
PORT_CONFIG = {"_class_name": "DDIMScheduler", "_diffusers_version": "0.25.0", "beta_end": 0.012,
               "beta_schedule": "scaled_linear", "beta_start": 0.00085, "clip_sample": False,
               "num_train_timesteps": 1000, "prediction_type": "epsilon", "set_alpha_to_one": False,
               "steps_offset": 1, "trained_betas": None}
SD21_PNDM_CONFIG = {"_class_name": "PNDMScheduler", "beta_end": 0.012, "beta_schedule": "scaled_linear",
                    "beta_start": 0.00085, "clip_sample": False, "num_train_timesteps": 1000,
                    "prediction_type": "epsilon", "set_alpha_to_one": False, "skip_prk_steps": True,
                    "steps_offset": 1, "trained_betas": None}
CONFIGS = {"port": PORT_CONFIG, "original-pt": MVDREAM_SCHEDULER_CONFIG, "sd21-pndm": SD21_PNDM_CONFIG,
           "trailing": {**PORT_CONFIG, "timestep_spacing": "trailing", "steps_offset": 0}}


def reference_ddim(config, steps):
    s = diffusers.DDIMScheduler.from_config({k: v for k, v in config.items() if not k.startswith("_")})
    s.set_timesteps(steps)
    return s


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("steps", [41, 50, 3])
def test_timesteps_and_alphas_equal_ddim_schedulers(name, steps):
    config = CONFIGS[name]
    ours = NoiseSchedule.from_config(config).schedule(steps)
    ref = reference_ddim(config, steps)
    assert list(ours.timesteps) == ref.timesteps.tolist()
    ac = ref.alphas_cumprod.double().numpy()
    np.testing.assert_array_equal(ours.alpha_bar, ac[list(ours.timesteps)])
    prev = [t - 1000 // steps for t in ours.timesteps]
    np.testing.assert_array_equal(ours.alpha_bar_prev,
                                  [ac[p] if p >= 0 else float(ref.final_alpha_cumprod) for p in prev])
    np.testing.assert_array_equal(ours.sigmas, [float(ref._get_variance(t, p) ** 0.5)  # the step's σ_t
                                                for t, p in zip(ours.timesteps, prev)])
    tail = ours.tail(1)
    assert tail.timesteps == ours.timesteps[1:] and np.array_equal(tail.alpha_bar, ours.alpha_bar[1:])


def test_original_checkpoint_defaults_are_mvdreams_ldm_schedule():
    """MVDream's sd-v2-base.yaml: betas linear in √ space (LDM's "linear"), DDIM steps c·k + 1 (uniform), ᾱ_prev
    of the last step ᾱ_0 — derived here independently of diffusers, for K dividing 1000."""
    betas = np.linspace(0.00085 ** 0.5, 0.012 ** 0.5, 1000, dtype=np.float64) ** 2
    ac = np.cumprod(1.0 - betas)
    for steps in (50, 25, 10):
        ours = NoiseSchedule.from_config(MVDREAM_SCHEDULER_CONFIG).schedule(steps)
        ldm = np.arange(0, 1000, 1000 // steps) + 1
        assert list(ours.timesteps) == ldm[::-1].tolist()
        np.testing.assert_allclose(ours.alpha_bar, ac[ldm[::-1]], rtol=1e-6)  # float32 vs float64
        prev = np.concatenate([[ac[0]], ac[ldm[:-1]]])[::-1]
        np.testing.assert_allclose(ours.alpha_bar_prev, prev, rtol=1e-6)
    assert MVDREAM_SCHEDULER == MVDREAM_SCHEDULER_CONFIG


def test_reverse_step_is_ddim_step_with_eta_one_and_the_noise_maps():
    steps = 41
    sched = NoiseSchedule.from_config(MVDREAM_SCHEDULER).schedule(steps)
    ref = reference_ddim(MVDREAM_SCHEDULER, steps)
    g = torch.Generator().manual_seed(0)
    for i in (0, 20, steps - 1):
        x, eps, z = (torch.randn(2, 4, 8, 8, generator=g) for _ in range(3))
        ours = sched.step(eps, i, x, z)
        theirs = ref.step(eps, ref.timesteps[i], x, eta=1.0, variance_noise=z).prev_sample
        assert torch.equal(ours, theirs)
        # μ + σ z with the σ read back from the step is the same step, to rounding.
        torch.testing.assert_close(sched.mean(eps, i, x) + sched.sigma(i) * z, theirs, atol=1e-6, rtol=1e-6)


def test_schedule_rejects_what_it_cannot_do():
    with pytest.raises(ValueError, match="epsilon"):
        NoiseSchedule.from_config({**MVDREAM_SCHEDULER, "prediction_type": "v_prediction"})
    with pytest.raises(ValueError, match="beta_schedule"):
        NoiseSchedule.from_config({**MVDREAM_SCHEDULER, "beta_schedule": "exotic"})
    with pytest.raises(ValueError, match="skip"):
        NoiseSchedule.from_config(MVDREAM_SCHEDULER).schedule(5).tail(5)


def _toy_eps(seed=1):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(4, 4, generator=g)
    return lambda x, i: torch.tanh(torch.einsum("nchw,cd->ndhw", x, w)) * (1.0 + 0.1 * i)


def test_inversion_with_any_noise_predictor_reproduces_x0():
    """Eq. 6–7 for an arbitrary deterministic ε̂: sampling with the noise maps retraces the trajectory
    bit for bit and lands on x₀ to float tolerance."""
    sched = NoiseSchedule.from_config(MVDREAM_SCHEDULER).schedule(12)
    x0 = torch.randn(4, 4, 8, 8, generator=torch.Generator().manual_seed(1))
    eps_fn = _toy_eps()
    noise = draw_noise(tuple(x0.shape), len(sched), seed=3)
    inv = invert(eps_fn, x0, sched, noise)
    assert inv.zs.shape == (12, 4, 4, 8, 8) and torch.isfinite(inv.zs).all()
    seen = []
    out = sample(eps_fn, inv.trajectory[0], inv.zs, sched, callback=lambda i, x: seen.append(x) or x)
    assert all(torch.equal(a, b) for a, b in zip(seen, inv.trajectory[1:], strict=True))
    torch.testing.assert_close(out, x0, atol=1e-5, rtol=0)
    # The trajectory's noisy latents are the independent draws of eq. 6 (up to the re-derivation).
    drawn = torch.stack(noisy_latents(x0, sched, noise)[:-1])
    torch.testing.assert_close(inv.trajectory[:-1], drawn, atol=1e-5, rtol=1e-5)
    # ... which are DDIMScheduler.add_noise of x₀ at each timestep.
    ref = reference_ddim(MVDREAM_SCHEDULER, 12)
    for i, t in enumerate(sched.timesteps):
        torch.testing.assert_close(drawn[i], ref.add_noise(x0, noise[i], torch.tensor([t])), atol=0, rtol=0)


def test_zeroing_the_last_noise_map_ends_at_the_last_mean():
    """The reference's reading: z_{t_K} = 0, so the reconstruction is μ_{t_K}, not x₀ (off by σ_K z_K)."""
    sched = NoiseSchedule.from_config(MVDREAM_SCHEDULER).schedule(6)
    x0 = torch.randn(4, 4, 8, 8, generator=torch.Generator().manual_seed(2))
    eps_fn = _toy_eps()
    noise = draw_noise(tuple(x0.shape), len(sched), seed=4)
    exact = invert(eps_fn, x0, sched, noise)
    ref = invert(eps_fn, x0, sched, noise, zero_last_noise=True)
    assert torch.equal(ref.zs[:-1], exact.zs[:-1]) and not ref.zs[-1].any()
    last_x = exact.trajectory[-2]
    mu = sched.mean(eps_fn(last_x, len(sched) - 1), len(sched) - 1, last_x)
    assert torch.equal(ref.trajectory[-1], mu)
    gap = (ref.trajectory[-1] - x0).abs().max()
    assert gap > 1e-3 and gap <= float(sched.sigma(len(sched) - 1)) * float(exact.zs[-1].abs().max()) + 1e-5


@pytest.fixture(scope="module")
def editor():
    comp = tiny_components(seed=0)
    return MVDreamEditor(**comp, config=MVDreamEditConfig(steps=4, resolution=64))


def test_views_inversion_then_sampling_reproduces_the_input_latents(editor):
    views = synthetic_views(64, seed=2)
    inv = editor.invert(views, "a red cat", seed=7)
    x0 = editor.encode_views(views)
    assert torch.equal(inv.x0, x0)
    out = editor.sample(inv, views, "a red cat")
    scale = float(x0.abs().max())
    torch.testing.assert_close(out, x0, atol=1e-5 * max(scale, 1.0), rtol=0)
    # Another prompt with the same noise maps does not reproduce the input (the maps carry no magic).
    other = editor.sample(inv, views, "a blue dog")
    assert (other - x0).abs().max() > 1e-3


def test_source_guidance_is_its_own_option(editor):
    """guidance_source (paper: 10 = guidance; DDPM_inversion: 3.5) drives the inversion only."""
    views = synthetic_views(64, seed=2)
    assert editor.config.guidance_source == 10.0 and editor.source_guidance == 10.0
    low = with_config(editor, guidance_source=3.5)
    a, b = editor.invert(views, "a red cat", seed=7), low.invert(views, "a red cat", seed=7)
    assert not torch.allclose(a.zs, b.zs)
    assert with_config(editor, guidance_source=None, guidance=7.0).source_guidance == 7.0
    with pytest.raises(ValueError, match="guidance_source"):
        MVDreamEditConfig(guidance_source=float("nan"))


def test_noise_maps_depend_on_the_seed(editor):
    views = synthetic_views(64, seed=2)
    a = editor.invert(views, "a red cat", seed=1)
    b = editor.invert(views, "a red cat", seed=1)
    c = editor.invert(views, "a red cat", seed=2)
    assert torch.equal(a.zs, b.zs)
    assert not torch.allclose(a.zs, c.zs)
