"""Every `(default X)` in `dytact ... --help` is what the command runs with.

Two kinds of option: those whose argparse default is the value (checked
against the help text directly), and the fitting options left at None so
the preset decides (checked against the FitConfig each command builds).
"""
from __future__ import annotations

import argparse
import re

import pytest

from dytact_nodes.cli import build_parser, main

STATED = re.compile(r"\(default:? ([^)]*)\)")


def _subparsers(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """(command words, parser) for every command and subcommand."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name), sub
                yield from _subparsers(sub, (*prefix, name))


def _stated(action: argparse.Action) -> str | None:
    m = STATED.search(action.help or "")
    return m.group(1) if m else None


def _literal(text: str):
    """The leading value of a stated default ("0: whole captures" -> 0.0, "cpu" -> "cpu"), or None for prose."""
    head = re.split(r"[:;,]", text, maxsplit=1)[0].strip()
    try:
        return float(head)
    except ValueError:
        pass
    if re.fullmatch(r"[A-Za-z_][\w./-]*", head):
        return head
    if re.fullmatch(r"[\d ]+", head):
        return [int(x) for x in head.split()]
    return None


def test_stated_defaults_are_the_parsers():
    checked = 0
    for words, sub in _subparsers(build_parser()):
        for action in sub._actions:
            text = _stated(action)
            if text is None or action.default is None or isinstance(action.default, bool):
                continue
            value = _literal(text)
            if value is None:
                continue
            default = action.default
            if isinstance(value, float):
                assert float(default) == value, (words, action.option_strings, text, default)
            elif isinstance(value, list):
                assert list(default) == value, (words, action.option_strings, text, default)
            else:
                assert str(default) == value, (words, action.option_strings, text, default)
            checked += 1
    assert checked >= 20


def _config(words: list[str]):
    """The FitConfig `dytact WORDS` would fit with, built as each command builds it."""
    from dytact_core.fit.cli import config_from_args

    args = build_parser().parse_args(words)
    if words[0] in ("process", "replay"):
        from dytact_nodes.cli.pipeline import _config as pipeline_config

        return args, pipeline_config(args)
    if words[0] == "batch":
        from dytact_nodes.batch import FIT_OPTIONS, Resources, task_config

        return args, task_config({k: getattr(args, k) for k in FIT_OPTIONS}, Resources())[1]
    return args, config_from_args(args)


FITTING = [["fit", "cap", "--out", "o"], ["eval"], ["process", "b.mcap", "--out", "o.mcap"],
           ["replay", "b.mcap", "--out", "o.mcap"], ["batch", "cap", "--out", "o"]]


@pytest.mark.parametrize("words", FITTING, ids=lambda w: w[0])
def test_fit_option_defaults_are_what_runs(words):
    args, config = _config(words)
    sub = dict(_subparsers(build_parser()))[(words[0],)]
    options = {a.dest: a for a in sub._actions}
    for dest, field in (("window", "window"), ("device", "device"), ("tau", "tau"), ("preset", "preset")):
        if dest in options and _stated(options[dest]) is not None:
            stated = _literal(_stated(options[dest]))
            actual = getattr(config, field)
            assert (float(actual) if isinstance(stated, float) else actual) == stated, (words[0], dest)
    if words[0] in ("process", "replay"):
        assert config.window == 8  # a stream is fitted in windows of 8, and the help says so
    assert "(default: the preset's)" in options["iterations"].help


def test_eval_defaults_are_the_benchmarks():
    from dytact_core.benchmark import DEFAULT_WORKERS, SEEDS, default_cases

    args = build_parser().parse_args(["eval"])
    assert tuple(args.seeds) == SEEDS and args.workers == DEFAULT_WORKERS
    assert default_cases(args.frames, args.views)[0].synth.frames == args.frames


def test_eval_refuses_too_few_frames_before_synthesizing(tmp_path, monkeypatch, capsys):
    import dytact_core.benchmark as benchmark

    def synthesized(*a, **k):
        raise AssertionError("a capture was synthesized before the settings were checked")

    monkeypatch.setattr(benchmark, "generate_capture", synthesized)
    assert main(["eval", "--frames", "5", "--preset", "tiny", "--out", str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err
    assert "field 'frames' is 5; the scenario needs at least 7" in err and err.count("\n") == 1
    assert not (tmp_path / "ev").exists()


def test_eval_report_only(tmp_path, capsys):
    import shutil
    from pathlib import Path

    assert main(["eval", "--report-only", "--out", str(tmp_path)]) == 2
    assert "results.json: no results to report" in capsys.readouterr().err
    committed = Path(__file__).resolve().parents[1] / "docs" / "benchmark" / "results.json"
    shutil.copy(committed, tmp_path / "results.json")
    assert main(["eval", "--report-only", "--out", str(tmp_path)]) == 0
    assert "| sphere grasp |" in (tmp_path / "report.md").read_text()
