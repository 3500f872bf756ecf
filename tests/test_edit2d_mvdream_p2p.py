"""Prompt-to-Prompt on the multi-view UNet: token maps, the maps the controller really uses, and that the
source branch and the UNet's processors are left alone.

The oracle lives here, not in the package: :class:`ReferenceP2PProcessor` overrides the processor's
``attend`` extension point with the slow, explicit path (A = softmax(QKᵀ/√d) in float32, edited, times V)
and records every layer's own and used maps. The fast path must match it within 1e-5 (absolute, relative
1e-4) per layer and 1e-4·max(1, max|latent|) on the final latents."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from preditor3d.edit2d.mvdream.blend import BatchLayout  # noqa: E402
from preditor3d.edit2d.mvdream.p2p import (  # noqa: E402
    P2PController, P2PProcessor, align_tokens, attention_controller, refinement_edit, refinement_mapper,
    replacement_edit, token_edit,
)
from preditor3d.edit2d.mvdream.pipeline import MVDreamEditConfig, MVDreamEditor, with_config  # noqa: E402
from preditor3d.edit2d.mvdream.testing import box_masks, synthetic_views, tiny_components, toy_tokenizer  # noqa: E402

torch.set_num_threads(1)
L = 77


@pytest.fixture(scope="module")
def tok():
    return toy_tokenizer()


def test_word_swap_maps_each_word_to_its_replacement(tok):
    e = replacement_edit(tok, "a red cat", "a zzz cat", L)  # "zzz" is 3 tokens in the toy vocabulary
    assert e.kind == "replace" and not e.keep.any()
    w = e.weights
    assert w[0, 0] == 1 and w[1, 1] == 1  # BOS, "a"
    np.testing.assert_allclose(w[2, 2:5], 1 / 3)  # "red" → the three tokens of "zzz"
    assert w[3, 5] == 1 and w[4, 6] == 1  # "cat" and end-of-text shift by two
    assert w[2].sum() == pytest.approx(1.0) and w[:, 5].sum() == 1
    same = replacement_edit(tok, "a red cat", "a blue cat", L)
    np.testing.assert_array_equal(same.weights, np.eye(L))  # equal token counts: position to position
    with pytest.raises(ValueError, match="same number of words"):
        replacement_edit(tok, "a cat", "a red cat", L)


def test_refinement_aligns_tokens_and_keeps_new_words(tok):
    e = refinement_edit(tok, "a cat", "a red cat with a hat", L)
    ids = tok("a red cat with a hat").input_ids
    assert e.kind == "refine" and len(ids) == 8
    # target: BOS a red cat with a hat EOS ; source: BOS a cat EOS
    np.testing.assert_array_equal(e.keep[:8], [0, 0, 1, 0, 1, 1, 1, 0])
    assert e.weights[0, 0] == e.weights[1, 1] == e.weights[2, 3] == e.weights[3, 7] == 1
    assert e.weights[:, 2].sum() == 0  # "red" has no source token
    assert e.weights[8, 8] == 1 and e.weights[:, 8].sum() == 1  # padding: the source's map at the same position
    assert align_tokens([5, 6, 7], [5, 9, 6, 7]) == [0, -1, 1, 2]
    assert token_edit(tok, "a cat", "a red cat", "auto", L).kind == "refine"
    assert token_edit(tok, "a cat", "a dog", "auto", L).kind == "replace"
    assert token_edit(tok, "a cat", "a dog", "none", L) is None


# Expected mappers derived by hand from prompt-to-prompt's seq_aligner (gap 0, match +1, mismatch −1; a tie at
# a cell goes left — the target token stays unaligned —, then up — a source token is skipped —, and only a
# strictly better diagonal aligns; traceback from the bottom-right corner). Tokens: S = start, E = end of text.
REFERENCE_MAPPERS = [
    # S a red cat E → S a cat with a red hat E: at (4,7)…(4,4) "left" ties leave hat, red, a, with unaligned;
    # (4,3) aligns cat↔cat; at (3,2) "up" skips the source's "red". So cat takes cat's map, red is new.
    ("a red cat", "a cat with a red hat", [0, 1, 3, -1, -1, -1, -1, 4]),
    # S a cat E → S a red cat E: cat↔cat, red new.
    ("a cat", "a red cat", [0, 1, -1, 2, 3]),
    # S a cat with a hat E → S a hat E: at (5,2) "up" beats the tying diagonal a↔a, so the target's "a" aligns
    # with the source's *first* "a" (position 1), not the one before "hat" (position 4).
    ("a cat with a hat", "a hat", [0, 1, 5, 6]),
    # S a cat E → S a red cat with a hat E
    ("a cat", "a red cat with a hat", [0, 1, -1, 2, -1, -1, -1, 3]),
]


@pytest.mark.parametrize("source,target,expected", REFERENCE_MAPPERS)
def test_refinement_alignment_breaks_ties_as_prompt_to_prompt(tok, source, target, expected):
    x, y = tok(source).input_ids, tok(target).input_ids
    assert len(y) == len(expected)  # one toy token per word
    assert align_tokens(x, y) == expected
    mapper, alphas = refinement_mapper(x, y, L)
    np.testing.assert_array_equal(mapper[: len(y)], expected)
    np.testing.assert_array_equal(mapper[len(y):], np.arange(len(y), L))  # padding: position to position
    np.testing.assert_array_equal(alphas, [float(m >= 0) for m in expected] + [1.0] * (L - len(y)))
    e = refinement_edit(tok, source, target, L)
    np.testing.assert_array_equal(e.keep, 1.0 - alphas)
    for j, i in enumerate(mapper):
        if alphas[j]:
            assert e.weights[i, j] == 1 and e.weights[:, j].sum() == 1
        else:
            assert e.weights[:, j].sum() == 0


def test_alignment_of_raw_sequences_and_edge_cases():
    assert align_tokens([], [1, 2]) == [-1, -1]
    assert align_tokens([1, 2], []) == []
    assert align_tokens([1, 2, 3], [1, 2, 3]) == [0, 1, 2]
    assert align_tokens([1, 2, 3], [4, 5, 6]) == [-1, -1, -1]  # mismatches never align (gap 0 beats −1)
    # A repeated token: the tie at the last cell (1,2) goes left, so the *last* target 7 stays unaligned.
    assert align_tokens([7], [7, 7]) == [0, -1]


@pytest.fixture(scope="module")
def editor():
    comp = tiny_components(seed=0)
    cfg = MVDreamEditConfig(steps=3, resolution=64, cross_replace=0.67, self_replace=0.34, self_max_tokens=16,
                            keep_outside="reconstruction")
    return MVDreamEditor(**comp, config=cfg)


@pytest.fixture(scope="module")
def scene():
    return synthetic_views(64, seed=1), box_masks(64)


Records = dict[tuple[int, str], dict[str, torch.Tensor]]


class ReferenceP2PProcessor(P2PProcessor):
    """The explicit reference: forms A = softmax(QKᵀ/√d), edits it as the module docstring claims, keeps
    ``{"own": A, "used": A′}`` (CPU float32, (rows, heads, queries, keys)) in ``records[(step, layer)]`` and
    returns A′V."""

    def __init__(self, controller: P2PController, name: str, records: Records) -> None:
        super().__init__(controller, name)
        self.records = records

    def attend(self, q, k, v, cross, active, rows, src, tid):
        c = self.controller
        scale = q.shape[-1] ** -0.5
        own = torch.softmax(torch.matmul(q.float(), k.float().transpose(-1, -2)) * scale, dim=-1)
        used = own.clone()
        if active:
            if cross:
                used[rows] = (torch.matmul(own[src], c.weights[tid][:, None])
                              + own[rows] * c.keep[tid][:, None, None, :])
            else:
                used[rows] = own[src]
        self.records[(c.step, self.name)] = {"own": own.detach().cpu(), "used": used.detach().cpu()}
        return torch.matmul(used, v.float()).to(v.dtype)


class ComparingP2PProcessor(ReferenceP2PProcessor):
    """Runs the fast path and the reference on every layer, checks they agree, and returns the fast one."""

    def attend(self, q, k, v, cross, active, rows, src, tid):
        ref = super().attend(q, k, v, cross, active, rows, src, tid)
        fast = P2PProcessor.attend(self, q, k, v, cross, active, rows, src, tid)
        torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-4, msg=lambda m: f"{self.name}: {m}")
        return fast


def run_with(editor, views, masks, source, target, processor=ReferenceP2PProcessor):
    """``editor.run`` through prepare / step / decode with ``processor`` in every layer: (result, records)."""
    records: Records = {}
    state = editor.prepare(views, masks, source, target)
    assert state.controller is not None
    with torch.inference_mode(), attention_controller(
            editor.unet, state.controller, processor=lambda c, name: processor(c, name, records)):
        for i in range(len(state.schedule)):
            editor.step(state, i)
    return editor.decode(state), records


def check_records(records, edit, layout, cross_steps, self_steps, self_max_tokens):
    rows_c, src_c, _ = layout.edited_rows(per_view=True)
    rows_s, src_s, _ = layout.edited_rows(per_view=False)
    w = torch.from_numpy(edit.weights)
    keep = torch.from_numpy(edit.keep)
    changed = {"cross": 0, "self": 0}
    for (step, name), rec in records.items():
        own, used = rec["own"], rec["used"]
        cross = name.endswith("attn2")
        rows, src = (rows_c, src_c) if cross else (rows_s, src_s)
        others = torch.ones(own.shape[0], dtype=torch.bool)
        others[rows] = False
        assert torch.equal(used[others], own[others]), name  # source and unconditional rows untouched
        if cross:
            active = step < cross_steps
            claimed = own[src] @ w + own[rows] * keep
        else:
            active = step < self_steps and own.shape[2] // layout.views <= self_max_tokens
            claimed = own[src]
        if active:
            torch.testing.assert_close(used[rows], claimed, atol=1e-6, rtol=1e-5)
            if not torch.allclose(own[rows], claimed, atol=1e-3):
                changed["cross" if cross else "self"] += 1
        else:
            assert torch.equal(used[rows], own[rows]), (step, name)
    return changed


def test_controller_replaces_exactly_the_maps_and_steps_it_claims(editor, scene, tok):
    views, masks = scene
    _, records = run_with(editor, views, masks, "a red cat", "a zzz cat")
    layout = BatchLayout(1, 1, 4)
    assert {s for s, _ in records} == {0, 1, 2}
    assert len(records) == 3 * len(editor.unet.attn_processors)
    changed = check_records(records, replacement_edit(tok, "a red cat", "a zzz cat", L), layout,
                            cross_steps=2, self_steps=1, self_max_tokens=16)
    assert changed["cross"] > 0 and changed["self"] > 0  # the replacement did change the targets' maps
    _, records2 = run_with(editor, views, masks, "a red cat", "a red cat with a hat")
    changed2 = check_records(records2, refinement_edit(tok, "a red cat", "a red cat with a hat", L), layout,
                             cross_steps=2, self_steps=1, self_max_tokens=16)
    assert changed2["cross"] > 0


def test_fast_path_equals_the_explicit_reference(editor, scene):
    views, masks = scene
    for target in ("a zzz cat", "a red cat with a hat"):
        fast = editor.run(views, masks, "a red cat", target)
        slow, _ = run_with(editor, views, masks, "a red cat", target)
        scale = max(1.0, float(np.abs(slow.latents).max()))
        np.testing.assert_allclose(fast.latents, slow.latents, atol=1e-4 * scale, rtol=0)
        # Layer by layer on the fast path's own inputs (checked inside the processor); the result is the run's.
        checked, records = run_with(editor, views, masks, "a red cat", target, processor=ComparingP2PProcessor)
        assert len(records) == 3 * len(editor.unet.attn_processors)
        assert np.array_equal(checked.latents, fast.latents)


def test_source_branch_is_untouched_by_the_controller(editor, scene):
    views, masks = scene
    on = editor.run(views, masks, "a red cat", "a zzz cat")
    off = with_config(editor, p2p="none").run(views, masks, "a red cat", "a zzz cat")
    assert np.array_equal(on.source_latents, off.source_latents)
    assert not np.allclose(on.latents, off.latents)  # while the target did change
    _, rec_on = run_with(editor, views, masks, "a red cat", "a zzz cat")
    _, rec_off = run_with(with_config(editor, cross_replace=0.0, self_replace=0.0), views, masks,
                          "a red cat", "a zzz cat")
    src_rows = BatchLayout(1, 1, 4).grid()[1] == 0
    src_samples = BatchLayout(1, 1, 4).grid(per_view=False)[1] == 0
    assert rec_on.keys() == rec_off.keys()
    for key, rec in rec_on.items():
        sel = src_rows if key[1].endswith("attn2") else src_samples
        assert torch.equal(rec["own"][sel], rec_off[key]["own"][sel]), key


def test_processors_are_restored_even_after_an_error(editor):
    unet = editor.unet
    before = unet.attn_processors
    ctrl = P2PController(BatchLayout(1, 1, 4), [None], 3, 0.5, 0.5, 16)
    with pytest.raises(RuntimeError, match="boom"):
        with attention_controller(unet, ctrl):
            assert all(p is not before[n] for n, p in unet.attn_processors.items())
            raise RuntimeError("boom")
    after = unet.attn_processors
    assert all(after[n] is before[n] for n in before)


def test_controller_checks_its_arguments():
    with pytest.raises(ValueError, match="one token edit per target"):
        P2PController(BatchLayout(1, 2, 4), [None], 3, 0.5, 0.5, 16)
    with pytest.raises(ValueError, match="cross_replace"):
        P2PController(BatchLayout(1, 1, 4), [None], 3, 1.5, 0.5, 16)
