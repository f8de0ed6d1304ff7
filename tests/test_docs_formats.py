"""docs/formats.md's "Your own capture" names the conventions a capture from elsewhere must follow.

Its Python example runs in tests/test_docs_snippets.py with every other one.
"""
from __future__ import annotations

from pathlib import Path

FORMATS = Path(__file__).resolve().parents[1] / "docs" / "formats.md"


def _own_capture() -> str:
    """From "Your own capture" through the field-by-field list and the importers, to "Hand models"."""
    text = FORMATS.read_text()
    return text[text.index("\n## Your own capture\n"):text.index("\n## Hand models\n")]


def test_section_names_the_conventions():
    text = _own_capture()
    for needle in ("capture.json", "cameras.json", "mano.npz", "object_init.ply", "masks/", "flat_hand_mean",
                   "1170", "778", "undistorted", "Without masks", "dytact import dexycb",
                   "dytact import hocap", "dytact import manus", "```python"):
        assert needle in text, needle
