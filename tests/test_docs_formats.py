"""The README's "Your own capture" section: every Python example in it runs."""
from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _section(title: str) -> str:
    text = README.read_text()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def test_examples_of_your_own_capture_run(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", _section("Your own capture"), flags=re.S)
    assert blocks, "the section has no Python example"
    monkeypatch.chdir(tmp_path)
    for code in blocks:
        exec(compile(code, f"{README}:Your own capture", "exec"), {"__name__": "readme_example"})
    assert (tmp_path / "my_capture" / "capture.json").is_file()


def test_section_names_the_conventions():
    text = _section("Your own capture")
    for needle in ("capture.json", "cameras.json", "mano.npz", "object_init.ply", "masks/", "flat_hand_mean",
                   "1170", "778", "undistorted", "Without masks", "dytact import dexycb",
                   "dytact import hocap", "dytact import manus"):
        assert needle in text, needle
