"""A generated block in a document: the lines between a BEGIN and an END marker, written by
the bench whose results they show, and read back by tests/test_generated_docs.py."""

from __future__ import annotations

from pathlib import Path


def read_block(doc: Path, begin: str, end: str) -> str:
    """The text between the markers (each must be there once)."""
    text = doc.read_text()
    if text.count(begin) != 1 or text.count(end) != 1:
        raise ValueError(f"{doc}: the markers {begin!r} and {end!r} must each be there once")
    return text.split(begin, 1)[1].split(end, 1)[0].strip()


def write_block(doc: Path, begin: str, end: str, body: str) -> None:
    """Put `body` between the markers, in place of what was there."""
    read_block(doc, begin, end)
    head, rest = doc.read_text().split(begin, 1)
    _, tail = rest.split(end, 1)
    doc.write_text(f"{head}{begin}\n{body.strip()}\n{end}{tail}")
