"""Prompt-to-Prompt (Hertz et al., ICLR 2023) on the multi-view UNet, as an attention controller.

The source and target branches run in one batch (see ``blend.BatchLayout``). For the prompted half of every
target row the controller edits the attention maps A = softmax(QKᵀ/√d):

* **cross-attention** (``attn2``), for the first ``cross_replace``·steps steps:
  A_tgt ← A_src · W + A_tgt ⊙ β, with a token map W (L_src × L_tgt) and per-target-token weights β:
  word swap (same number of words, P2P's ``AttentionReplace``) maps each source word's tokens to the
  target word's (W of 1s, or 1/n when token counts differ; β = 0); refinement (added words,
  ``AttentionRefine``) aligns the token sequences globally, with ``seq_aligner``'s scores and tie-breaking,
  and takes the source map for aligned tokens and padding (W[m_j, j] = 1) while new tokens keep their own
  map (β_j = 1).
* **self-attention** (``attn1``, MVDream's attention over the tokens of all 4 views), for the first
  ``self_replace``·steps steps and only in layers with at most ``self_max_tokens`` tokens per view:
  A_tgt ← A_src (P2P injects only the coarser layers).

Fast path: the maps are never materialised. Since A′V = A_src(W V_tgt) + A_tgt(β ⊙ V_tgt) and
A_src V_tgt is attention with the source's queries and keys, both terms are single
``scaled_dot_product_attention`` calls. Source rows and unconditional rows are never touched.

Install the controller with :func:`attention_controller`, a context manager that restores the UNet's
original processors on exit, also after an error. Extension point: one layer's attention (q, k, v → the
output before the out-projection) is :meth:`P2PProcessor.attend`; a subclass passed as ``processor=`` to
:func:`attention_controller` can observe or replace it (the tests' explicit, recording reference does).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .blend import BatchLayout
from .config import P2PMode
from .unet import Attention, MultiViewUNet



# ----------------------------------------------------------------------------------------------------------
# Token maps


@dataclass(frozen=True)
class TokenEdit:
    """How a target prompt's cross-attention maps come from the source's: A_tgt ← A_src·W + A_tgt⊙β.

    ``weights`` W is (L, L) float32 with rows indexing source tokens and columns target tokens; ``keep`` β is
    (L,) float32 (1 where a target token keeps its own map). ``kind`` is "replace" or "refine".
    """

    kind: str
    weights: np.ndarray
    keep: np.ndarray


def _word_token_ids(tokenizer: Any, words: Sequence[str]) -> list[list[int]]:
    return [list(tokenizer(w, add_special_tokens=False).input_ids) for w in words]


def _check_concatenation(tokenizer: Any, prompt: str, per_word: list[list[int]]) -> None:
    whole = list(tokenizer(prompt, add_special_tokens=False).input_ids)
    if whole != [t for w in per_word for t in w]:
        raise ValueError(f"prompt {prompt!r} does not tokenize word by word (its tokens cross spaces); "
                         "use p2p='refine' for it")


def replacement_edit(tokenizer: Any, source: str, target: str, length: int) -> TokenEdit:
    """Word swap: prompts with the same number of (space-separated) words; differing words swap maps."""
    sw, tw = source.split(), target.split()
    if len(sw) != len(tw):
        raise ValueError(f"a word-swap (replace) edit needs prompts with the same number of words, got "
                         f"{len(sw)} in source {source!r} and {len(tw)} in target {target!r}")
    s_ids, t_ids = _word_token_ids(tokenizer, sw), _word_token_ids(tokenizer, tw)
    _check_concatenation(tokenizer, source, s_ids)
    _check_concatenation(tokenizer, target, t_ids)
    w = np.zeros((length, length), dtype=np.float32)
    w[0, 0] = 1.0  # start-of-text token
    i = j = 1
    for a, b in zip(s_ids, t_ids, strict=True):
        na, nb = len(a), len(b)
        if na == nb:
            for k in range(na):
                if i + k < length and j + k < length:
                    w[i + k, j + k] = 1.0
        else:
            w[i:min(i + na, length), j:min(j + nb, length)] = 1.0 / nb
        i, j = i + na, j + nb
    while i < length and j < length:  # end-of-text and padding, position by position
        w[i, j] = 1.0
        i, j = i + 1, j + 1
    return TokenEdit("replace", w, np.zeros(length, dtype=np.float32))


#: Prompt-to-Prompt's alignment scores (``seq_aligner.ScoreParams(gap=0, match=1, mismatch=-1)``).
GAP, MATCH, MISMATCH = 0, 1, -1
#: Traceback moves, in P2P's order of preference when scores tie: left (a target token left unaligned), up
#: (a source token dropped), diagonal (aligned).
_LEFT, _UP, _DIAG = 1, 2, 3


def align_tokens(x: Sequence[int], y: Sequence[int]) -> list[int]:
    """Global (Needleman–Wunsch) alignment of token sequences as P2P's ``seq_aligner.global_align`` scores and
    traces it back: gap 0, match +1, mismatch −1; at every cell a tie goes to *left* (y's token unaligned),
    then *up* (x's token skipped), and only a strictly better diagonal aligns. Returns, for each position of
    ``y``, the aligned position of ``x``, or −1 (P2P's ``mapper_y_to_x``)."""
    n, m = len(x), len(y)
    score = np.zeros((n + 1, m + 1), dtype=np.int64)
    score[0, :] = np.arange(m + 1) * GAP
    score[:, 0] = np.arange(n + 1) * GAP
    move = np.zeros((n + 1, m + 1), dtype=np.int8)
    move[0, 1:], move[1:, 0] = _LEFT, _UP
    same = np.asarray(x)[:, None] == np.asarray(y)[None, :] if n and m else np.zeros((n, m), bool)
    for i in range(1, n + 1):  # the recurrence is sequential along both axes
        for j in range(1, m + 1):
            left = score[i, j - 1] + GAP
            up = score[i - 1, j] + GAP
            diag = score[i - 1, j - 1] + (MATCH if same[i - 1, j - 1] else MISMATCH)
            best = max(left, up, diag)
            score[i, j] = best
            move[i, j] = _LEFT if best == left else (_UP if best == up else _DIAG)
    match = [-1] * m
    i, j = n, m
    while i > 0 or j > 0:
        step = move[i, j]
        if step == _DIAG:
            i, j = i - 1, j - 1
            match[j] = i
        elif step == _LEFT:
            j -= 1
        else:
            i -= 1
    return match


def refinement_mapper(x: Sequence[int], y: Sequence[int], length: int) -> tuple[np.ndarray, np.ndarray]:
    """P2P's ``get_mapper``: (mapper, alphas), each (length,). Target token j < len(y) takes source token
    ``mapper[j]`` when aligned (alpha 1) and keeps its own map otherwise (alpha 0); positions from len(y) on
    (padding) take the source's map at the same position (mapper[j] = j, alpha 1)."""
    x, y = list(x)[:length], list(y)[:length]
    match = np.asarray(align_tokens(x, y), dtype=np.int64)
    mapper = np.arange(length, dtype=np.int64)
    alphas = np.ones(length, dtype=np.float32)
    mapper[: len(y)] = match
    alphas[: len(y)] = (match >= 0).astype(np.float32)
    return mapper, alphas


def refinement_edit(tokenizer: Any, source: str, target: str, length: int) -> TokenEdit:
    """Refinement (words added or changed anywhere, P2P's ``AttentionRefine``): A_tgt[:, j] ← A_src[:, m_j]
    for aligned tokens and padding, A_tgt[:, j] kept for new tokens; W[m_j, j] = alpha_j, β_j = 1 − alpha_j."""
    x = list(tokenizer(source).input_ids)
    y = list(tokenizer(target).input_ids)
    mapper, alphas = refinement_mapper(x, y, length)
    w = np.zeros((length, length), dtype=np.float32)
    cols = np.arange(length)
    aligned = alphas > 0
    w[mapper[aligned], cols[aligned]] = 1.0
    return TokenEdit("refine", w, (1.0 - alphas).astype(np.float32))


def token_edit(tokenizer: Any, source: str, target: str, mode: P2PMode, length: int) -> TokenEdit | None:
    """The cross-attention edit for a prompt pair: "auto" is a word swap when both prompts have the same
    number of words and a refinement otherwise; "none" gives None."""
    if mode == "none":
        return None
    if mode == "auto":
        mode = "replace" if len(source.split()) == len(target.split()) else "refine"
    if mode == "replace":
        return replacement_edit(tokenizer, source, target, length)
    if mode == "refine":
        return refinement_edit(tokenizer, source, target, length)
    raise ValueError(f"p2p mode must be auto, replace, refine or none, got {mode!r}")


# ----------------------------------------------------------------------------------------------------------
# Controller and processor


class P2PController:
    """Which maps to edit, at which step; shared by the processors of every attention layer.

    ``edits`` holds one :class:`TokenEdit` per target branch (None: that target gets no cross-attention edit).
    ``steps`` is the number of denoising steps of the edit; the pipeline calls :meth:`begin_step` before
    each UNet call.
    """

    def __init__(self, layout: BatchLayout, edits: Sequence[TokenEdit | None], steps: int,
                 cross_replace: float, self_replace: float, self_max_tokens: int,
                 device: torch.device | str = "cpu") -> None:
        if len(edits) != layout.targets:
            raise ValueError(f"need one token edit per target branch: {layout.targets} targets, {len(edits)} edits")
        for name, frac in (("cross_replace", cross_replace), ("self_replace", self_replace)):
            if not 0.0 <= frac <= 1.0:
                raise ValueError(f"{name} must be a fraction of the steps in [0, 1], got {frac}")
        self.layout = layout
        self.cross_steps = int(steps * cross_replace)
        self.self_steps = int(steps * self_replace)
        self.self_max_tokens = int(self_max_tokens)
        self.step = 0
        dev = torch.device(device)
        lengths = {e.weights.shape[0] for e in edits if e is not None}
        if len(lengths) > 1:
            raise ValueError(f"token edits disagree on the prompt length: {sorted(lengths)}")
        length = lengths.pop() if lengths else 1
        w = np.zeros((max(layout.targets, 1), length, length), dtype=np.float32)
        keep = np.ones((max(layout.targets, 1), length), dtype=np.float32)
        self.cross_edited = torch.zeros(max(layout.targets, 1), dtype=torch.bool)
        for r, e in enumerate(edits):
            if e is not None:
                w[r], keep[r], self.cross_edited[r] = e.weights, e.keep, True
            else:
                w[r] = np.eye(length, dtype=np.float32)  # unused: the rows are filtered out below
        self.weights = torch.from_numpy(w).to(dev)
        self.keep = torch.from_numpy(keep).to(dev)
        # Whether any edited target keeps some of its own maps (refinement): decided here, on the CPU, so the
        # processors never synchronise with the GPU to find out.
        self.any_keep = bool(torch.from_numpy(keep)[self.cross_edited].any())
        self._rows: dict[tuple[bool, bool], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        for per_view in (True, False):
            rows, src, tid = layout.edited_rows(per_view)
            self._rows[(per_view, False)] = (rows.to(dev), src.to(dev), tid.to(dev))
            sel = self.cross_edited[tid]
            self._rows[(per_view, True)] = (rows[sel].to(dev), src[sel].to(dev), tid[sel].to(dev))

    def begin_step(self, step: int) -> None:
        self.step = int(step)

    def rows(self, cross: bool, per_view: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(edited rows, their source rows, their target index) for a layer kind."""
        return self._rows[(per_view, cross)]

    def cross_active(self) -> bool:
        return self.step < self.cross_steps and bool(self.cross_edited.any())

    def self_active(self, tokens_per_view: int) -> bool:
        return self.step < self.self_steps and tokens_per_view <= self.self_max_tokens


class P2PProcessor:
    """Attention processor that applies a :class:`P2PController` in one layer.

    Subclasses may override :meth:`attend` to observe or replace how the layer's attention is computed.
    """

    def __init__(self, controller: P2PController, name: str) -> None:
        self.controller = controller
        self.name = name

    def __call__(self, attn: Attention, x: torch.Tensor, context: torch.Tensor | None) -> torch.Tensor:
        c = self.controller
        q, k, v = attn.qkv(x, context)
        cross = attn.is_cross
        per_view = cross  # cross-attention rows are views; 3D self-attention rows are whole samples
        expected = c.layout.rows if per_view else c.layout.rows // c.layout.views
        if q.shape[0] != expected:
            raise ValueError(f"attention layer {self.name} got {q.shape[0]} rows but the edit batch has {expected}")
        if cross:
            active = c.cross_active()
        else:
            active = c.self_active(q.shape[2] // c.layout.views)
        rows, src, tid = c.rows(cross, per_view)
        return attn.project_out(self.attend(q, k, v, cross, active and rows.numel() > 0, rows, src, tid))

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, cross: bool, active: bool,
               rows: torch.Tensor, src: torch.Tensor, tid: torch.Tensor) -> torch.Tensor:
        """The layer's attention output (rows, heads, queries, dim), before the out-projection.

        q, k, v: (rows, heads, tokens, dim); ``cross``: a cross-attention layer; ``active``: whether the
        edit applies at this layer and step; ``rows``/``src``/``tid``: the edited rows, their source rows and
        their target index (:meth:`P2PController.rows`). The edited rows' maps follow the module docstring.
        """
        o = F.scaled_dot_product_attention(q, k, v)
        if active:
            o[rows] = self._edited(q, k, v, cross, rows, src, tid)
        return o

    def _edited(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, cross: bool,
                rows: torch.Tensor, src: torch.Tensor, tid: torch.Tensor) -> torch.Tensor:
        """Attention output of the edited rows without forming the maps (see the module docstring)."""
        c = self.controller
        vt = v[rows]
        if not cross:
            return F.scaled_dot_product_attention(q[src], k[src], vt)  # A_src · V_tgt
        w = c.weights[tid].to(vt.dtype)[:, None]  # (n, 1, L_src, L_tgt)
        o = F.scaled_dot_product_attention(q[src], k[src], torch.matmul(w, vt))  # A_src · (W V_tgt)
        if c.any_keep:  # A_tgt · (β ⊙ V_tgt), the refinement's new tokens
            keep = c.keep[tid].to(vt.dtype)[:, None, :, None]
            o = o + F.scaled_dot_product_attention(q[rows], k[rows], keep * vt)
        return o


#: Builds one layer's processor from the controller and the layer's name (a :class:`P2PProcessor` subclass).
ProcessorFactory = Callable[[P2PController, str], P2PProcessor]


@contextmanager
def attention_controller(unet: MultiViewUNet, controller: P2PController,
                         processor: ProcessorFactory = P2PProcessor) -> Iterator[P2PController]:
    """Install ``controller`` in every attention layer of ``unet`` for the ``with`` block, one
    ``processor(controller, name)`` per layer; the original processors are put back on exit, whatever
    happens inside."""
    saved = unet.attn_processors
    try:
        unet.set_attn_processor({name: processor(controller, name) for name in saved})
        yield controller
    finally:
        unet.set_attn_processor(saved)
