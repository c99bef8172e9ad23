"""Helpers for the markdown files under experiments/results/ that more than one writer shares."""

from __future__ import annotations


def kept_sections(previous: str, written: str) -> str:
    """The ``## `` sections of ``previous`` (a results file's old text) whose headings ``written`` (what a
    benchmark writes now) does not have: sections another script owns (speed.md's Memory) or recorded by
    hand (quality.md's experiments), to append after the new tables so that a re-run keeps them."""
    own = {line for line in written.splitlines() if line.startswith("## ")}
    parts = previous.split("\n## ")[1:]
    kept = ["## " + part.rstrip("\n") + "\n" for part in parts if "## " + part.splitlines()[0] not in own]
    return "".join("\n" + part for part in kept)
