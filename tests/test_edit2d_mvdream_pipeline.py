"""The MVDream editor end to end on a tiny random model: masks, seeds, regions, outputs and input checks."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from preditor3d.cameras import four_view_rig  # noqa: E402
from preditor3d.edit2d.mvdream.pipeline import MVDreamEditConfig, MVDreamEditor, with_config  # noqa: E402
from preditor3d.edit2d.mvdream.testing import box_masks, synthetic_views, tiny_components  # noqa: E402
from preditor3d.types import Views  # noqa: E402

torch.set_num_threads(1)
SRC, TGT = "a red cat", "a blue dog"


@pytest.fixture(scope="module")
def editor():
    comp = tiny_components(seed=0)
    return MVDreamEditor(**comp, config=MVDreamEditConfig(steps=3, resolution=64, self_max_tokens=16))


@pytest.fixture(scope="module")
def views():
    return synthetic_views(64, seed=3)


def random_masks(seed, size=64):
    rng = np.random.default_rng(seed)
    m = np.zeros((4, size, size), dtype=bool)
    for k in range(4):
        y, x = rng.integers(0, size - 16, 2)
        h, w = rng.integers(4, 24, 2)
        m[k, y:y + h, x:x + w] = True
    return m


def test_empty_mask_gives_the_source_reconstruction_bit_for_bit(editor, views):
    zero = np.zeros((4, 64, 64), dtype=bool)
    rec = with_config(editor, keep_outside="reconstruction").run(views, zero, SRC, TGT)
    assert np.array_equal(rec.latents[0, 0], rec.source_latents[0])
    assert np.array_equal(rec.rgb[0, 0], rec.reconstruction[0])
    assert np.array_equal(rec.decoded[0, 0], rec.reconstruction[0])  # same latents, same decode
    raw = with_config(editor, keep_outside="none").run(views, zero, SRC, TGT)
    assert np.array_equal(raw.rgb[0, 0], raw.reconstruction[0])
    inp = editor.run(views, zero, SRC, TGT)  # default keep_outside="input"
    assert np.array_equal(inp.rgb[0, 0], views.rgb) and np.array_equal(inp.alpha[0, 0], views.alpha)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_outside_the_mask_stays_the_source(editor, views, seed):
    masks = random_masks(seed)
    res = with_config(editor, keep_outside="reconstruction").run(views, masks, SRC, TGT)
    x0 = res.input_latents
    # The source branch is the inversion: it lands on the input's latents.
    np.testing.assert_allclose(res.source_latents[0], x0, atol=1e-5 * max(1.0, np.abs(x0).max()), rtol=0)
    # Latents outside the (max-pooled) mask equal the source's exactly.
    lat = torch.nn.functional.adaptive_max_pool2d(torch.from_numpy(masks).float()[:, None], x0.shape[-2:])[:, 0] > 0.5
    outside = ~lat.numpy()[:, None].repeat(4, axis=1)
    assert np.array_equal(res.latents[0, 0][outside], res.source_latents[0][outside])
    assert not np.allclose(res.latents[0, 0], res.source_latents[0])  # and inside it something changed
    # Pixels outside the mask are the decoded input latents, to float tolerance.
    vae_rec = editor.decode_latents(torch.from_numpy(x0))
    np.testing.assert_allclose(res.rgb[0, 0][~masks], vae_rec[~masks], atol=1e-4)
    inp = editor.run(views, masks, SRC, TGT)
    assert np.array_equal(inp.rgb[0, 0][~masks], views.rgb[~masks])
    assert np.array_equal(inp.alpha[0, 0][~masks], views.alpha[~masks])


def test_seeds_control_the_result(editor, views):
    masks = box_masks(64)
    a = editor.run(views, masks, SRC, TGT, seeds=5)
    b = editor.run(views, masks, SRC, TGT, seeds=5)
    c = editor.run(views, masks, SRC, TGT, seeds=6)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.latents, b.latents)
    assert not np.allclose(a.latents, c.latents)
    both = editor.run(views, masks, SRC, TGT, seeds=[5, 6])  # several seeds in one batched call
    assert both.rgb.shape == (2, 1, 4, 64, 64, 3) and both.seeds == (5, 6)
    np.testing.assert_allclose(both.latents[0], a.latents[0], atol=1e-4)
    np.testing.assert_allclose(both.latents[1], c.latents[0], atol=1e-4)


def test_several_regions_in_one_call_equal_separate_calls(editor, views):
    m1, m2 = box_masks(64, lo=0.1, hi=0.4), box_masks(64, lo=0.5, hi=0.9)
    both = editor.run(views, np.stack([m1, m2]), SRC, [TGT, "a green cat"])
    one = editor.run(views, m1, SRC, TGT)
    two = editor.run(views, m2, SRC, "a green cat")
    assert both.rgb.shape == (1, 2, 4, 64, 64, 3) and both.targets == (TGT, "a green cat")
    np.testing.assert_allclose(both.latents[0, 0], one.latents[0, 0], atol=1e-4)
    np.testing.assert_allclose(both.latents[0, 1], two.latents[0, 0], atol=1e-4)
    shared = editor.run(views, np.stack([m1, m2]), SRC, TGT)  # one prompt shared by both regions
    assert shared.targets == (TGT, TGT)


def test_fused_edit_equals_inversion_then_sampling(editor, views):
    """Without P2P and feature blending and with a full mask, a target branch is plain DDPM sampling with the
    inversion's noise maps: the fused single pass gives the same latents as the two separate passes."""
    plain = with_config(editor, p2p="none", feature_blend=False)
    full = np.ones((4, 64, 64), dtype=bool)
    fused = plain.run(views, full, SRC, TGT, seeds=9)
    inv = editor.invert(views, SRC, seed=9)
    two_pass = editor.sample(inv, views, TGT).numpy()
    np.testing.assert_allclose(fused.latents[0, 0], two_pass, atol=1e-4 * max(1.0, np.abs(two_pass).max()))


def test_edit_protocol_and_outputs(editor, views):
    masks = box_masks(64)
    out = editor.edit(views, masks, SRC, TGT)
    assert isinstance(out, Views) and out.rig is views.rig and out.rgb.shape == views.rgb.shape
    assert out.rgb.dtype == np.float32 and out.rgb.min() >= 0 and out.rgb.max() <= 1
    assert set(np.unique(out.alpha[masks])) <= {0.0, 1.0}
    assert np.all(out.rgb[masks][out.alpha[masks] == 0] == 1.0)  # white where transparent
    res = editor.run(views, masks, SRC, TGT, return_intermediates=True)
    assert res.intermediates.shape == (3, 1, 1, 4, 4, 8, 8) and res.predicted_x0.shape == res.intermediates.shape
    assert np.array_equal(res.intermediates[-1], res.latents)
    assert set(res.timings) == {"encode", "denoise", "decode", "total"}


def test_views_of_another_size_are_resized_in_and_out(editor):
    views = synthetic_views(96, seed=0)
    masks = box_masks(96)
    out = editor.edit(views, masks, SRC, TGT)
    assert out.rgb.shape == (4, 96, 96, 3)
    assert np.array_equal(out.rgb[~masks], views.rgb[~masks])


def test_skip_starts_later(editor, views):
    res = with_config(editor, steps=4, skip=2).run(views, box_masks(64), SRC, TGT, return_intermediates=True)
    assert res.intermediates.shape[0] == 2


def test_input_checks(editor, views):
    masks = box_masks(64)
    with pytest.raises(ValueError, match="bool"):
        editor.run(views, masks.astype(np.uint8), SRC, TGT)
    with pytest.raises(ValueError, match="masks must be"):
        editor.run(views, masks[:, :32], SRC, TGT)
    with pytest.raises(ValueError, match="target prompts"):
        editor.run(views, np.stack([masks, masks, masks]), SRC, [TGT, TGT])
    two = Views(rgb=views.rgb[:2], alpha=views.alpha[:2],
                rig=type(views.rig)("two", four_view_rig(size=64).cameras[:2]))
    with pytest.raises(ValueError, match="4 views"):
        editor.run(two, masks[:2], SRC, TGT)
    with pytest.raises(ValueError, match="skip"):
        MVDreamEditConfig(steps=3, skip=3)
    with pytest.raises(ValueError, match="keep_outside"):
        MVDreamEditConfig(keep_outside="all")
    with pytest.raises(ValueError, match="same number of words"):
        with_config(editor, p2p="replace").run(views, masks, SRC, "a cat")


def test_run_is_prepare_then_steps_then_decode(editor, views):
    from preditor3d.edit2d.mvdream.p2p import attention_controller

    masks = box_masks(64)
    ref = editor.run(views, masks, SRC, TGT, seeds=3)
    state = editor.prepare(views, masks, SRC, TGT, seeds=3)
    assert state.x.shape == (1, 2, 4, 4, 8, 8) and len(state.schedule) == editor.config.steps
    with attention_controller(editor.unet, state.controller):
        for i in range(len(state.schedule)):
            editor.step(state, i)
    out = editor.decode(state)
    assert np.array_equal(out.latents, ref.latents) and np.array_equal(out.rgb, ref.rgb)


def test_fused_edit_with_the_references_zeroed_last_noise(editor, views):
    """zero_last_noise: the source branch ends at μ of the last step (not x₀), exactly as the stand-alone
    inversion with that option, and the fused edit still equals inversion-then-sampling."""
    ref = with_config(editor, p2p="none", feature_blend=False, zero_last_noise=True)
    full = np.ones((4, 64, 64), dtype=bool)
    fused = ref.run(views, full, SRC, TGT, seeds=9)
    inv = ref.invert(views, SRC, seed=9)
    assert not inv.zs[-1].any()
    np.testing.assert_allclose(fused.source_latents[0], inv.trajectory[-1].numpy(), atol=1e-5)
    assert np.abs(fused.source_latents[0] - fused.input_latents).max() > 1e-4  # no longer lands on x₀
    np.testing.assert_allclose(fused.latents[0, 0], ref.sample(inv, views, TGT).numpy(), atol=1e-4)


def test_skip_and_source_guidance_reach_the_fused_loop(editor, views):
    """skip: the edit starts at t_{skip+1} of the same DDIM sub-schedule; the fused loop equals inversion then
    sampling on that tail, with the source guided by guidance_source and the target by guidance."""
    cfg = dict(p2p="none", feature_blend=False, steps=4, skip=2, guidance_source=3.5, guidance=7.0)
    ed = with_config(editor, **cfg)
    sched = ed.schedule()
    assert sched.timesteps == with_config(editor, steps=4).schedule().timesteps[2:]
    full = np.ones((4, 64, 64), dtype=bool)
    fused = ed.run(views, full, SRC, TGT, seeds=4)
    inv = ed.invert(views, SRC, seed=4)
    np.testing.assert_allclose(fused.source_latents[0], fused.input_latents, atol=1e-5)
    np.testing.assert_allclose(fused.latents[0, 0], ed.sample(inv, views, TGT, guidance=7.0).numpy(), atol=1e-4)
    other = with_config(ed, guidance_source=10.0).run(views, full, SRC, TGT, seeds=4)
    assert not np.allclose(other.latents, fused.latents)  # the source guidance changes the noise maps z_t
