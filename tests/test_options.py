"""Options from config dataclasses: defaults and help text come from the field, once."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Literal

import pytest

from preditor3d.options import Opt, add_options, default_of, field_docs, from_args


@dataclass(frozen=True)
class Toy:
    """A config for the tests."""

    size: int = 7
    """Pixels per side, at 100% zoom."""
    mode: Literal["fast", "fine"] = "fast"
    """How to run."""
    keep: bool = True
    """Keep the input."""
    verbose: bool = False
    """Say more."""
    ratio: float | None = None
    """A ratio; unset means automatic."""
    tags: tuple[str, ...] = field(default_factory=tuple)
    undocumented: int = 3


def parser(opts) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="toy")
    add_options(p, Toy, opts)
    return p


def test_docs_and_defaults_come_from_the_dataclass():
    assert field_docs(Toy) == {"size": "Pixels per side, at 100% zoom.", "mode": "How to run.", "keep": "Keep the input.",
                               "verbose": "Say more.", "ratio": "A ratio; unset means automatic."}
    assert default_of(Toy, "tags") == ()
    with pytest.raises(ValueError, match="no default"):
        @dataclass
        class NoDefault:
            x: int
        default_of(NoDefault, "x")


def test_parsed_arguments_build_the_config():
    p = parser(["size", Opt("mode", flag="--run"), "keep", "verbose", Opt("ratio", type=float)])
    assert from_args(Toy, p.parse_args([])) == Toy()
    cfg = from_args(Toy, p.parse_args(["--size", "9", "--run", "fine", "--no-keep", "--verbose", "--ratio", "0.5"]))
    assert cfg == Toy(size=9, mode="fine", keep=False, verbose=True, ratio=0.5)
    assert from_args(Toy, p.parse_args([]), size=11).size == 11


def test_literal_fields_offer_their_values_and_help_shows_the_default(capsys):
    p = parser(["size", "mode", "ratio"])
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "slow"])
    assert "invalid choice: 'slow'" in capsys.readouterr().err
    text = " ".join(p.format_help().split())
    assert "Pixels per side, at 100% zoom (default: 7)" in text
    assert "{fast,fine}" in text and "How to run (default: fast)" in text
    assert "(default: off)" in text


def test_a_parser_type_checks_ranges():
    def small(text: str) -> int:
        v = int(text)
        if v > 10:
            raise argparse.ArgumentTypeError("at most 10")
        return v
    p = parser([Opt("size", type=small)])
    with pytest.raises(SystemExit):
        p.parse_args(["--size", "11"])
    assert from_args(Toy, p.parse_args(["--size", "10"])).size == 10


def test_types_follow_the_annotation_and_floats_are_finite(capsys):
    p = parser(["size", "ratio"])
    args = p.parse_args(["--size", "9", "--ratio", "0.25"])
    assert (args.size, args.ratio) == (9, 0.25)
    for bad in (["--ratio", "nan"], ["--ratio", "inf"], ["--size", "1.5"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)
    assert "expected a finite number" in capsys.readouterr().err
