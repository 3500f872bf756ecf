"""The changing concepts of a prompt pair: what goes away and what comes (PrEditor3D §3.2).

The paper "identif[ies] the changing concept by comparing the original prompt y_i and the editing
prompt y_e" and grounds it in the views. This module does that comparison with a word-level alignment
(difflib's longest-matching-blocks alignment on lower-cased words) plus a little English phrase
structure, with no model and no dictionary download:

* **swap** — ``"a chicken riding a car" → "a cat riding a car"``: chicken → cat.
* **insertion** — ``"a pink monster" → "a pink monster with sunglasses"``: → sunglasses.
* **deletion** — ``"a sofa with a red pillow" → "a sofa with no pillow"``: red pillow →.
  Negated phrases (``no X``, ``with no X``, ``without X``, ``not wearing X``) mark X as absent from
  that prompt before the alignment, so ``"a sofa with no pillow" → "a sofa with a red pillow"`` is an
  insertion of "red pillow". The CLIP metrics' edited phrase F_TW of a deletion is the target's own word
  for it when it has one ("pillow" here), see :attr:`ConceptChange.edited`.
* **attribute changes** — ``"a happy ginger cat" → "a sad ginger cat"``: the changed modifier is
  extended to the noun it modifies (happy ginger cat → sad ginger cat), so the detector grounds an
  object rather than an adjective. Likewise ``"a monster" → "a pink monster"`` is monster → pink monster.
* **multi** — several of the above at once (``"a chicken in a racing car" → "a cat with a tail in a
  racing car"``: chicken → cat, and → tail).

Words are split into *content* words (nouns, adjectives, noun modifiers) and *boundary* words
(determiners, prepositions, conjunctions, pronouns, auxiliaries, negations, relation verbs such as
"riding", "holding", "wearing"); a concept is a run of content words. The heuristics are documented
where they are applied; ``tests/test_segment_concepts.py`` pins them on real prompt pairs. This is the one
prompt differ of the project: it feeds Grounding DINO (``segment.grounded``) and the CLIP_diff texts F_TW /
F_TG of the evaluation (``evaluate.clip.edit_phrases``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from difflib import SequenceMatcher
from typing import Literal

Kind = Literal["swap", "insertion", "deletion", "multi", "none"]

#: The word Grounding DINO / the CLIP metrics use in place of an edited concept (paper, supp. §6.4:
#: "a chicken riding a bike" → "cat riding a bike" has the generic text "object riding a bike").
GENERIC_WORD = "object"

_DETERMINERS = frozenset(
    "a an the some any this that these those its his her their my your our one two three four five six "
    "several many few each every another both".split())
_PREPOSITIONS = frozenset(
    "with in on at of by for from to into onto under over above below behind beside besides near next "
    "inside outside atop around between through against along across beneath underneath upon within "
    "like as off up down out top front among toward towards via".split())
_CONJUNCTIONS = frozenset("and or but while plus nor then & so".split())
_PRONOUNS = frozenset("it he she they him them who which whose itself himself herself".split())
_AUXILIARIES = frozenset("is are was were be been being has have had having does do did can will".split())
_NEGATIONS = frozenset("no not without".split())
_ADVERBS = frozenset("very really quite slightly also too just even".split())
#: Verb forms that relate two objects ("a chicken *riding* a car"); never part of a concept unless
#: right after a determiner ("a *flying* car").
_RELATION_VERBS = frozenset(
    "wearing holding riding carrying sitting standing lying eating drinking playing reading driving "
    "flying hugging wielding brandishing using pulling pushing sipping smoking waving throwing swinging "
    "juggling kicking chasing biting looking resting sleeping walking running jumping dancing singing "
    "perched mounted placed seated made covered filled dressed topped surrounded wrapped "
    "holds wears rides carries sits stands lies eats drinks plays reads drives flies hugs wields uses "
    "contains containing featuring".split())
#: Words ending in -ing/-ed that are nouns or adjectives, not participles.
_NOT_PARTICIPLES = frozenset(
    "king ring wing thing string spring swing sling sing building painting ceiling earring pudding "
    "wedding sibling duckling dumpling icing frosting stuffing clothing lightning morning evening "
    "bed red shed sled head bread thread seed weed reed steed speed tweed sacred naked wicked hundred".split())

_BOUNDARY = _DETERMINERS | _PREPOSITIONS | _CONJUNCTIONS | _PRONOUNS | _AUXILIARIES | _NEGATIONS | _ADVERBS
_TOKEN = re.compile(r"[a-z0-9]+(?:['’\-][a-z0-9]+)*|[^\sa-z0-9]")


@dataclass(frozen=True)
class Change:
    """One unit of change: ``removed`` → ``added`` (None on the side where nothing is)."""

    kind: Literal["swap", "insertion", "deletion"]
    removed: str | None
    added: str | None


@dataclass(frozen=True)
class ConceptChange:
    """What a prompt pair changes.

    removed: concepts that go away (to ground on the original views), in prompt order.
    added: concepts that come (to ground on the edited views).
    source_concept / target_concept: ``removed`` / ``added`` as Grounding DINO text — lower-case
    phrases each ending with a dot (``"cat. tail."``); ``""`` when there is nothing.
    generic_prompt: the prompt with each edited word or phrase replaced by ``"object"`` (the
    CLIP_diff-noedit text F_TG of the paper's evaluation), e.g. ``"object riding a car"``.
    edited: the edited words or phrases as the *target* prompt names them (F_TW's, CLIP_diff-edit): what
    comes, and for what goes away the X of the target's own "no X" / "without X" when it names it
    (``"a sofa with a red pillow" → "a sofa with no pillow"``: ``("pillow",)``), else the removed phrase.
    kind: ``swap``/``insertion``/``deletion`` for a single change, ``multi`` for several, ``none``.
    changes: the individual units, in prompt order.
    """

    source: str
    target: str
    removed: tuple[str, ...]
    added: tuple[str, ...]
    source_concept: str
    target_concept: str
    generic_prompt: str
    kind: Kind
    changes: tuple[Change, ...]
    edited: tuple[str, ...] = ()

    @property
    def edit_text(self) -> str:
        """F_TW's text: the edited phrases joined with " and " (``"cat"``, ``"cat and tail"``); "" if none."""
        return " and ".join(self.edited)


def grounding_text(phrases: str | tuple[str, ...] | list[str]) -> str:
    """Grounding DINO's text format: lower-case phrases, each ending with a dot (``"cat. tail."``).

    Accepts one phrase, a dot-separated string (``"cat . tail"``) or a sequence; repeated phrases are
    kept once; an empty input gives ``""``.
    """
    if isinstance(phrases, str):
        phrases = phrases.split(".")
    seen: list[str] = []
    for p in phrases:
        p = " ".join(p.lower().replace(".", " ").split())
        if p and p not in seen:
            seen.append(p)
    return " ".join(f"{p}." for p in seen)


def tokenize(prompt: str) -> list[str]:
    """Lower-case words (hyphenated words and apostrophes kept) and single punctuation marks."""
    return _TOKEN.findall(prompt.lower())


def _is_word(tok: str) -> bool:
    return tok[0].isalnum()


def _boundaries(tokens: list[str]) -> list[bool]:
    """Per token: True where it cannot be part of a concept (see the module docstring)."""
    out: list[bool] = []
    for k, tok in enumerate(tokens):
        prev = tokens[k - 1] if k > 0 else None
        nxt = tokens[k + 1] if k + 1 < len(tokens) else None
        if not _is_word(tok) or tok in _BOUNDARY:
            out.append(True)
            continue
        after_determiner = prev in _DETERMINERS
        if tok in _RELATION_VERBS:
            out.append(not after_determiner)
            continue
        # A participle closes a clause or takes an object: "a dog sleeping", "a cat sitting on a mat".
        # Before a content word it is a modifier: "a racing car"; after a determiner, a noun or adjective.
        participle = ((tok.endswith("ing") and len(tok) > 4) or (tok.endswith("ed") and len(tok) > 4))
        if participle and tok not in _NOT_PARTICIPLES and not after_determiner:
            ends = nxt is None or not _is_word(nxt) or nxt in _BOUNDARY
            out.append(ends)
            continue
        out.append(False)
    return out


def _chunks(bound: list[bool], lo: int, hi: int) -> list[tuple[int, int]]:
    """Maximal runs [a, b) of content tokens inside [lo, hi)."""
    runs: list[tuple[int, int]] = []
    start = None
    for k in range(lo, hi):
        if not bound[k] and start is None:
            start = k
        elif bound[k] and start is not None:
            runs.append((start, k))
            start = None
    if start is not None:
        runs.append((start, hi))
    return runs


def _negations(tokens: list[str], bound: list[bool]) -> tuple[list[tuple[int, int]], list[int]]:
    """Negated phrases: their content spans and the token indices to drop before the alignment.

    Recognised: ``no X``, ``with no X``, ``without [det] X``, ``not <verb> [det] X``.
    """
    spans: list[tuple[int, int]] = []
    drop: set[int] = set()
    k = 0
    while k < len(tokens):
        tok = tokens[k]
        if tok not in _NEGATIONS:
            k += 1
            continue
        start = k - 1 if tok == "no" and k > 0 and tokens[k - 1] == "with" else k
        j = k + 1
        if tok == "not" and j < len(tokens) and tokens[j] in _RELATION_VERBS:
            j += 1
        while j < len(tokens) and tokens[j] in _DETERMINERS:
            j += 1
        end = j
        while end < len(tokens) and not bound[end]:
            end += 1
        if end > j:
            spans.append((j, end))
            drop.update(range(start, end))
        k = max(end, k + 1)
    return spans, sorted(drop)


def _singular(word: str) -> str:
    return word[:-1] if len(word) > 3 and word.endswith("s") and not word.endswith("ss") else word


def _text(tokens: list[str], span: tuple[int, int]) -> str:
    return " ".join(tokens[span[0]:span[1]])


def _join(tokens: list[str]) -> str:
    return re.sub(r" ([,.;:!?…])", r"\1", " ".join(tokens))


def _attach(chunks: list[list[str]], span_empty: bool, touch_left: bool, touch_right: bool,
            left: list[str], right: list[str]) -> list[list[str]]:
    """Attach the unchanged words of the changed noun phrase (``left``/``right`` of the span) to one side.

    A side whose changed span starts (ends) with a content word gets ``left`` (``right``) joined to its
    first (last) chunk; a side with an empty span (pure insertion/deletion) gets ``left + right`` as a
    chunk of its own, so "a monster" → "a pink monster" reads monster → pink monster.
    """
    if span_empty:
        ctx = left + right
        return [ctx] if ctx else []
    out = [list(c) for c in chunks]
    if left and touch_left:
        out[0] = left + out[0]
    if right and touch_right:
        out[-1] = out[-1] + right
    return out


def changing_concepts(source: str, target: str) -> ConceptChange:
    """Align ``source`` (y_i) and ``target`` (y_e) word by word and return what changes."""
    if not isinstance(source, str) or not isinstance(target, str):
        raise ValueError(f"source and target prompts must be strings, got {type(source).__name__} and "
                         f"{type(target).__name__}")
    s_all, t_all = tokenize(source), tokenize(target)
    s_neg, s_drop = _negations(s_all, _boundaries(s_all))
    t_neg, t_drop = _negations(t_all, _boundaries(t_all))
    # Reduced prompts (negated phrases removed) and maps from reduced to full token positions.
    s_keep = [k for k in range(len(s_all)) if k not in set(s_drop)]
    t_keep = [k for k in range(len(t_all)) if k not in set(t_drop)]
    s = [s_all[k] for k in s_keep]
    t = [t_all[k] for k in t_keep]
    sb, tb = _boundaries(s), _boundaries(t)

    changes: list[Change] = []
    raw_added: list[tuple[int, int]] = []    # edited spans in t_all positions (for the generic prompt)
    raw_removed: list[tuple[int, int]] = []  # in s_all positions
    ops = SequenceMatcher(None, s, t, autojunk=False).get_opcodes()
    for n, (op, i1, i2, j1, j2) in enumerate(ops):
        if op == "equal":
            continue
        rem = _chunks(sb, i1, i2)
        add = _chunks(tb, j1, j2)
        raw_removed += [(s_keep[a], s_keep[b - 1] + 1) for a, b in rem]
        raw_added += [(t_keep[a], t_keep[b - 1] + 1) for a, b in add]
        rem_w = [s[a:b] for a, b in rem]
        add_w = [t[a:b] for a, b in add]
        # Left: a change that starts right after content words of its noun phrase extends to them
        # ("a robot dog" → "a robot cat": robot dog → robot cat; "an android" → "an android chicken":
        # android → android chicken). Those words lie in the equal block before, identical on both sides.
        prev = ops[n - 1] if n > 0 and ops[n - 1][0] == "equal" else None
        left: list[str] = []
        if prev is not None:
            k = i1 - 1
            while k >= prev[1] and not sb[k]:
                left.insert(0, s[k])
                k -= 1
        # Right: a change that ends right before the noun it modifies extends to it
        # ("a happy ginger cat" → "a sad ginger cat"; "a monster" → "a pink monster").
        nxt = ops[n + 1] if n + 1 < len(ops) and ops[n + 1][0] == "equal" else None
        right: list[str] = []
        if nxt is not None:
            k = i2
            while k < nxt[2] and not sb[k]:
                right.append(s[k])
                k += 1
        ls, lt = i2 > i1 and not sb[i1], j2 > j1 and not tb[j1]        # spans start with content
        rs, rt = i2 > i1 and not sb[i2 - 1], j2 > j1 and not tb[j2 - 1]  # spans end with content
        left = left if (ls or lt) else []
        right = right if (rs or rt) else []
        rem_w = _attach(rem_w, i2 == i1, ls, rs, left, right)
        add_w = _attach(add_w, j2 == j1, lt, rt, left, right)
        rem_str = [" ".join(w) for w in rem_w]
        add_str = [" ".join(w) for w in add_w]
        for k in range(max(len(rem_str), len(add_str))):
            r = rem_str[k] if k < len(rem_str) else None
            a = add_str[k] if k < len(add_str) else None
            changes.append(Change("swap" if r and a else ("deletion" if r else "insertion"), r, a))

    # Negations: "no X" in the target deletes X unless the alignment already removed it; "no X" in both
    # prompts cancels; "no X" only in the source is the absence the target then fills (already an
    # insertion found by the alignment, or nothing to do).
    s_neg_heads = {_singular(s_all[b - 1]) for a, b in s_neg}
    removed_heads = {_singular(c.removed.split()[-1]) for c in changes if c.removed}
    for a, b in t_neg:
        head = _singular(t_all[b - 1])
        if head in s_neg_heads or head in removed_heads:
            continue
        changes.append(Change("deletion", _text(t_all, (a, b)), None))
        removed_heads.add(head)

    removed = tuple(dict.fromkeys(c.removed for c in changes if c.removed))
    added = tuple(dict.fromkeys(c.added for c in changes if c.added))
    # F_TW: what comes; for what goes away, the target's own words for it ("no pillow" → "pillow").
    t_neg_named = {_singular(t_all[b - 1]): _text(t_all, (a, b)) for a, b in t_neg}
    edited = tuple(dict.fromkeys(
        c.added if c.added else t_neg_named.get(_singular(c.removed.split()[-1]), c.removed)  # type: ignore[union-attr]
        for c in changes))
    kind: Kind = "none" if not changes else (changes[0].kind if len(changes) == 1 else "multi")
    return ConceptChange(
        source=source, target=target, removed=removed, added=added,
        source_concept=grounding_text(removed), target_concept=grounding_text(added),
        generic_prompt=_generic(s_all, t_all, raw_removed, raw_added),
        kind=kind, changes=tuple(changes), edited=edited)


def _generic(s_all: list[str], t_all: list[str], raw_removed: list[tuple[int, int]],
             raw_added: list[tuple[int, int]]) -> str:
    """The target prompt with each added word or phrase (and a determiner right before it) replaced by
    ``"object"``; for pure deletions the source prompt with the removed phrases replaced."""
    tokens, spans = (t_all, raw_added) if raw_added else (s_all, raw_removed)
    if not spans:
        return _join(tokens)
    out: list[str] = []
    k = 0
    for a, b in sorted(spans):
        out += tokens[k:a]
        if out and out[-1] in _DETERMINERS:
            out.pop()
        if not (out and out[-1] == GENERIC_WORD):
            out.append(GENERIC_WORD)
        k = b
    out += tokens[k:]
    return _join(out)
