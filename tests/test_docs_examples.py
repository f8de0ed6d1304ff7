"""The Python examples of docs/viewing.md and docs/learning.md run as written."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from dytact_nodes.cli import main

DOCS = Path(__file__).resolve().parents[1] / "docs"


def python_blocks(name: str) -> list[str]:
    blocks = re.findall(r"^```python\n(.*?)^```", (DOCS / name).read_text(), flags=re.S | re.M)
    assert blocks, f"{name} has no python example"
    return blocks


@pytest.fixture
def workdir(fit_output, tmp_path, monkeypatch):
    """A folder holding what the examples name: fit_out (a `dytact fit` output) and its contacts.parquet."""
    _, fit = fit_output
    shutil.copytree(fit, tmp_path / "fit_out")
    assert main(["export", str(tmp_path / "fit_out" / "contacts.npz"), "--format", "parquet",
                 "--out", str(tmp_path / "contacts.parquet")]) == 0
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    datasets = pytest.importorskip("datasets")
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", tmp_path / "hf")  # not the user's cache
    return tmp_path


@pytest.mark.parametrize("doc", ["viewing.md", "learning.md"])
def test_examples_run(doc, workdir, capsys):
    pytest.importorskip("rerun")
    for i, code in enumerate(python_blocks(doc)):
        exec(compile(code, f"{doc} example {i + 1}", "exec"), {"__name__": f"docs_{i}"})
    printed = capsys.readouterr().out
    assert printed.strip(), f"the examples of {doc} printed nothing"
    if doc == "viewing.md":
        assert (workdir / "fit_out.rrd").is_file() and (workdir / "heatmap.png").is_file()
