"""Changing concepts from prompt pairs (segment/concepts.py), on real prompt pairs.

Most pairs are the paper's own (PrEditor3D Fig. 1, 5, 6 and the supplementary); the rest are the kind of
pairs its evaluation and the related work (Vox-E, MVEdit) use.
"""

import pytest

from preditor3d.segment.concepts import (Change, changing_concepts, grounding_text, tokenize)

# (source, target, kind, removed, added)
PAIRS = [
    # --- the paper's pairs
    ("a chicken riding a car", "a cat riding a car", "swap", ("chicken",), ("cat",)),
    ("a chicken in a racing car", "a cat in a racing car", "swap", ("chicken",), ("cat",)),
    ("a chicken in a racing car", "a dog in a racing car", "swap", ("chicken",), ("dog",)),
    ("a chicken in a racing car", "a chicken in a jeep", "swap", ("racing car",), ("jeep",)),
    ("a chicken in a racing car", "a cat with a tail in a racing car", "multi", ("chicken",), ("cat", "tail")),
    ("a chicken riding a bike", "cat riding a bike", "swap", ("chicken",), ("cat",)),
    ("a viking with a mustache, helmet", "a viking with a mustache, party hat", "swap", ("helmet",), ("party hat",)),
    ("a viking with a mustache, helmet", "a viking with a red pepper, helmet", "swap", ("mustache",),
     ("red pepper",)),
    ("a cannon in a wooden cart", "a flamethrower in a wooden cart", "swap", ("cannon",), ("flamethrower",)),
    ("a cannon in a wooden cart", "a trebuchet in a wooden cart", "swap", ("cannon",), ("trebuchet",)),
    ("a truck carrying clay", "a truck carrying pizza", "swap", ("clay",), ("pizza",)),
    ("an android", "an android chicken wearing a tie", "multi", ("android",), ("android chicken", "tie")),
    ("a house in a forest", "a house in a treasure cave", "swap", ("forest",), ("treasure cave",)),
    ("a skull holding a sword", "a skull holding a viking axe", "swap", ("sword",), ("viking axe",)),
    ("a tomato with fork behind its head", "a tomato with worm behind its head", "swap", ("fork",), ("worm",)),
    ("a cowboy holding a pistol", "a cowboy with a robot arm holding a pistol", "insertion", (), ("robot arm",)),
    ("a robot dog", "a robot cat with a robot tail", "multi", ("robot dog",), ("robot cat", "robot tail")),
    ("hogwarts castle with main tower in the middle", "hogwarts castle with batman tower in the middle", "swap",
     ("main tower",), ("batman tower",)),
    ("a sofa with no pillow", "a sofa with a red pillow", "insertion", (), ("red pillow",)),
    ("a pink circular monster", "a pink circular monster with sunglasses", "insertion", (), ("sunglasses",)),
    ("a sculpture holding a stone basket", "a sculpture holding a stone fruit", "swap", ("stone basket",),
     ("stone fruit",)),
    ("a happy ginger cat", "a sad ginger cat", "swap", ("happy ginger cat",), ("sad ginger cat",)),
    ("a ginger cat", "a ginger cat with sunglasses", "insertion", (), ("sunglasses",)),
    ("a fork", "a worm", "swap", ("fork",), ("worm",)),
    ("a cannon", "a trebuchet", "swap", ("cannon",), ("trebuchet",)),
    # --- the and the evaluation's kinds
    ("a pink monster", "a pink monster with sunglasses", "insertion", (), ("sunglasses",)),
    ("a sofa with a red pillow", "a sofa with no pillow", "deletion", ("red pillow",), ()),
    ("a sofa with a red pillow", "a sofa", "deletion", ("red pillow",), ()),
    ("a cat with a hat", "a cat without a hat", "deletion", ("hat",), ()),
    ("a man wearing a hat", "a man not wearing a hat", "deletion", ("hat",), ()),
    ("a man", "a man without a hat", "deletion", ("hat",), ()),
    ("a knight holding a shield and a sword", "a knight holding a shield", "deletion", ("sword",), ()),
    ("a mug with a handle", "a mug", "deletion", ("handle",), ()),
    ("a dog", "a dog wearing sunglasses", "insertion", (), ("sunglasses",)),
    ("a teddy bear", "a teddy bear wearing a crown and a scarf", "multi", (), ("crown", "scarf")),
    ("a chicken wearing a hat", "a cat wearing sunglasses", "multi", ("chicken", "hat"), ("cat", "sunglasses")),
    ("a horse", "a unicorn", "swap", ("horse",), ("unicorn",)),
    ("a red car", "a blue car", "swap", ("red car",), ("blue car",)),
    ("a wooden chair", "a metal chair", "swap", ("wooden chair",), ("metal chair",)),
    ("a monster", "a pink monster", "swap", ("monster",), ("pink monster",)),
    ("a lamp on a table", "a vase on a table", "swap", ("lamp",), ("vase",)),
    ("a dog sleeping on a rug", "a cat sleeping on a rug", "swap", ("dog",), ("cat",)),
    ("a cat on a bed", "a dog on a bed", "swap", ("cat",), ("dog",)),
    ("a golden ring", "a silver ring", "swap", ("golden ring",), ("silver ring",)),
    ("a bunny with long ears", "a bunny with short ears", "swap", ("long ears",), ("short ears",)),
    ("a vase made of clay", "a vase made of gold", "swap", ("clay",), ("gold",)),
    ("A Chicken riding a car.", "A cat riding a car.", "swap", ("chicken",), ("cat",)),
    ("a cat", "a cat", "none", (), ()),
]


@pytest.mark.parametrize("source,target,kind,removed,added", PAIRS, ids=[f"{p[0]}->{p[1]}" for p in PAIRS])
def test_real_prompt_pairs(source, target, kind, removed, added):
    c = changing_concepts(source, target)
    assert (c.kind, c.removed, c.added) == (kind, removed, added)
    assert c.source_concept == grounding_text(removed)
    assert c.target_concept == grounding_text(added)


@pytest.mark.parametrize("source,target,kind,removed,added", PAIRS)
def test_the_kind_follows_from_what_goes_and_comes(source, target, kind, removed, added):
    """The kind is not a separate judgement: nothing changes, an insertion removes nothing, a deletion adds
    nothing, a swap exchanges one phrase for one, anything else is several changes."""
    c = changing_concepts(source, target)
    expected = ("none" if not c.removed and not c.added else
                "insertion" if not c.removed and len(c.added) == 1 else
                "deletion" if not c.added and len(c.removed) == 1 else
                "swap" if len(c.removed) == len(c.added) == 1 else "multi")
    assert c.kind == expected


@pytest.mark.parametrize("source,target,kind,removed,added", PAIRS[:-1])
def test_concepts_are_words_of_their_own_prompt(source, target, kind, removed, added):
    c = changing_concepts(source, target)
    s_words, t_words = set(tokenize(source)), set(tokenize(target))
    for phrase in c.removed:
        assert set(phrase.split()) <= s_words | t_words  # negated objects are named only by the target
    for phrase in c.added:
        assert set(phrase.split()) <= t_words


# "a man" → "a man without a hat" deletes the hat the picture shows, but "a man without a hat" → "a man"
# asks for nothing: a prompt that does not name a hat does not ask for one.
REVERSIBLE = [p for p in PAIRS
              if p[2] in ("swap", "insertion", "deletion") and p[:2] != ("a man", "a man without a hat")]


@pytest.mark.parametrize("source,target,kind,removed,added", REVERSIBLE)
def test_reversing_a_pair_swaps_what_goes_and_what_comes(source, target, kind, removed, added):
    back = changing_concepts(target, source)
    assert back.removed == added and back.added == removed
    assert back.kind == {"swap": "swap", "insertion": "deletion", "deletion": "insertion"}[kind]


def test_change_units_pair_swaps_and_insertions():
    c = changing_concepts("a chicken in a racing car", "a cat with a tail in a racing car")
    assert c.changes == (Change("swap", "chicken", "cat"), Change("insertion", None, "tail"))


@pytest.mark.parametrize("source,target,generic", [
    ("a chicken riding a bike", "cat riding a bike", "object riding a bike"),   # the supplementary's example
    ("a chicken riding a car", "a cat riding a car", "object riding a car"),    # the example
    ("a pink monster", "a pink monster with sunglasses", "a pink monster with object"),
    ("a sofa with a red pillow", "a sofa with no pillow", "a sofa with object"),
    ("a skull holding a sword", "a skull holding a viking axe", "a skull holding object"),
    ("a cat", "a cat", "a cat"),
])
def test_generic_prompt(source, target, generic):
    assert changing_concepts(source, target).generic_prompt == generic


def test_grounding_text_is_lower_case_phrases_ending_with_dots():
    assert grounding_text("Chicken") == "chicken."
    assert grounding_text(("cat", "Tail", "cat")) == "cat. tail."
    assert grounding_text("viking axe . party hat.") == "viking axe. party hat."
    assert grounding_text("") == "" and grounding_text(()) == ""


def test_non_string_prompts_are_refused():
    with pytest.raises(ValueError, match="source and target prompts must be strings"):
        changing_concepts(None, "a cat")  # type: ignore[arg-type]


def test_random_prompt_pairs_never_fail_and_stay_consistent():
    import random

    vocab = ("a an the cat dog red blue big chicken riding holding wearing with without no not and in on of , . "
             "hat sunglasses racing car sofa pillow sitting sleeping viking axe sword stone made").split()
    rng = random.Random(0)
    for _ in range(500):
        s = " ".join(rng.choice(vocab) for _ in range(rng.randint(0, 9)))
        t = " ".join(rng.choice(vocab) for _ in range(rng.randint(0, 9)))
        c = changing_concepts(s, t)
        words = set(tokenize(s)) | set(tokenize(t))
        assert all(set(p.split()) <= words for p in c.removed + c.added)
        assert all(set(p.split()) <= set(tokenize(t)) for p in c.added)
        assert c.kind == ("none" if not c.changes else c.changes[0].kind if len(c.changes) == 1 else "multi")
        assert c.source_concept == grounding_text(c.removed) and c.target_concept == grounding_text(c.added)
        if s == t:
            assert c.kind == "none" and c.generic_prompt == " ".join(tokenize(s)).replace(" ,", ",").replace(" .", ".")


# The CLIP_diff texts (F_TW, F_TG) come from the same differ as the grounded concepts.
@pytest.mark.parametrize("source,target,edited,generic", [
    ("a pink monster", "a pink monster with sunglasses", ("sunglasses",), "a pink monster with object"),  # insertion
    ("a sofa with a red pillow", "a sofa with no pillow", ("pillow",), "a sofa with object"),  # deletion, "no X"
    ("a cat with a hat", "a cat without a hat", ("hat",), "a cat with object"),               # deletion, "without X"
    ("a sofa with a red pillow", "a sofa", ("red pillow",), "a sofa with object"),            # deletion, unnamed
    ("a chicken riding a car", "a cat riding a car", ("cat",), "object riding a car"),        # swap
    ("a chicken wearing a hat", "a cat wearing sunglasses", ("cat", "sunglasses"), "object wearing object"),
])
def test_edited_phrases_for_the_clip_metrics(source, target, edited, generic):
    c = changing_concepts(source, target)
    assert c.edited == edited and c.edit_text == " and ".join(edited) and c.generic_prompt == generic
    # Every edited phrase is named by the target, or (a deletion the target does not name) by the source.
    t_words, s_words = set(tokenize(target)), set(tokenize(source))
    for phrase, change in zip(c.edited, c.changes):
        assert set(phrase.split()) <= (t_words if change.added or set(phrase.split()) <= t_words else s_words)
