"""Every example in README.md and docs/*.md runs as written, and every `dytact` command line in them parses.

Per file, in a fresh folder, the examples run in the order they appear, as a
reader would follow them: each ```python block in its own namespace (files
that one block writes, the next can read), and each shell block marked
``<!-- run: REASON -->`` line by line, every line a `dytact` command. A
block that cannot run here (a ROS launch, a Ray cluster, a dataset) says
why in ``<!-- not run: REASON -->`` right before it; a reason is required.

Statically, every `dytact ...` command in a shell block or in an inline
code span must name an existing (sub)command, and each of its `--flags`
must exist in that command's argparse parser (`dytact node NAME ...` hands
the rest of its line to the node, whose parameters `dytact node NAME --help`
lists, so only the node's name is checked there).
"""
from __future__ import annotations

import argparse
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FENCE = re.compile(r"^```([\w-]*)[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)
MARKER = re.compile(r"<!--\s*(not run|run)\s*(?::\s*(.*?))?\s*-->\s*\Z", re.S)
PYTHON = ("python", "py")
SHELL = ("bash", "sh", "shell", "console", "")


def documents() -> list[Path]:
    """README.md and every page under docs/ (found here, so new pages are checked without a change)."""
    return [README, *sorted((ROOT / "docs").glob("*.md"))]


@dataclass
class Block:
    path: Path
    line: int
    lang: str
    code: str
    marker: str | None  # "run" / "not run", from the comment right before the block
    reason: str

    def where(self) -> str:
        return f"{_name(self.path)}:{self.line}"


def blocks(path: Path) -> list[Block]:
    text = path.read_text()
    out = []
    for m in FENCE.finditer(text):
        before = text[:m.start()].rstrip()
        mark = MARKER.search(before[before.rfind("\n") + 1:]) if before else None
        out.append(Block(path, text.count("\n", 0, m.start()) + 1, m.group(1).lower(), m.group(2),
                         mark.group(1) if mark else None, (mark.group(2) or "").strip() if mark else ""))
    return out


def _lines(code: str) -> list[str]:
    """Shell lines with backslash continuations joined."""
    return code.replace("\\\n", " ").splitlines()


def _name(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def commands(path: Path) -> list[tuple[str, str]]:
    """(where, command text) for every `dytact ...` in the file's shell blocks and inline code spans."""
    found = []
    for b in blocks(path):
        if b.lang in SHELL:
            for k, line in enumerate(_lines(b.code)):
                words = line.strip().removeprefix("$ ").split(maxsplit=1)
                if words and (words[0] == "dytact" or words[0].endswith("/bin/dytact")):
                    found.append((f"{b.where()}+{k + 1}", "dytact " + (words[1] if len(words) > 1 else "")))
    prose = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), path.read_text())
    for m in re.finditer(r"`([^`\n]+)`", prose):
        if re.match(r"dytact(\s|$)", m.group(1)) and not re.match(r"dytact [\w-]+:", m.group(1)):  # not output
            found.append((f"{_name(path)}:{prose.count(chr(10), 0, m.start()) + 1}", m.group(1)))
    # A table row about one command (| `dytact fit CAPTURE --out DIR` | ... `--preset`, `--window` ... |):
    # the flags its cells name are that command's.
    for k, line in enumerate(prose.splitlines()):
        spans = re.findall(r"`([^`\n]+)`", line)
        if line.startswith("| `dytact ") and spans:
            flags = [f for f in spans[1:] if re.fullmatch(r"--[\w-]+", f)]
            if flags:
                found.append((f"{_name(path)}:{k + 1}", " ".join([spans[0], *flags])))
    return found


def _tokens(command: str) -> list[str]:
    command = command.split(" #", 1)[0]
    try:
        words = shlex.split(command)
    except ValueError:  # an unbalanced quote in prose
        words = command.split()
    return [w.strip("[]") for w in words[1:]]


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser] | None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return None


def check_command(command: str, parser: argparse.ArgumentParser | None = None) -> list[str]:
    """What is wrong with one documented `dytact ...` line: unknown (sub)commands and flags."""
    from dytact_nodes.cli import build_parser

    return _check(_tokens(command), parser or build_parser(), "dytact")


def _check(words: list[str], parser: argparse.ArgumentParser, name: str) -> list[str]:
    subs = _subcommands(parser)
    positional = [w for w in words if not w.startswith("-")]
    if subs is not None and positional and positional[0] not in ("...", "COMMAND"):
        head = positional[0]
        before = words[:words.index(head)]
        errors = _check_flags(before, parser, name)
        rest = words[words.index(head) + 1:]
        for choice in head.split("|"):
            if choice not in subs:
                errors.append(f"{name}: no subcommand {choice!r} (has {sorted(subs)})")
            elif f"{name} {choice}" == "dytact node":
                node = [w for w in rest if not w.startswith("-")][:1]
                for n in node[0].split("|") if node and node[0] != "..." else []:
                    if n not in subs[choice]._option_string_actions and n not in _node_names(subs[choice]):
                        errors.append(f"dytact node: no node {n!r}")
            else:
                errors += _check(rest, subs[choice], f"{name} {choice}")
        return errors
    return _check_flags(words, parser, name)


def _node_names(parser: argparse.ArgumentParser) -> list[str]:
    return next(a.choices for a in parser._actions if a.dest == "name")


def _check_flags(words: list[str], parser: argparse.ArgumentParser, name: str) -> list[str]:
    errors = []
    for w in words:
        if w == "--ros-args":  # the rest is ROS's
            break
        if w.startswith("--") and len(w) > 2:
            flag = w.split("=", 1)[0]
            if flag not in parser._option_string_actions:
                errors.append(f"{name}: no option {flag}")
    return errors


# -- the markers --------------------------------------------------------------------
def test_markers_give_a_reason_and_fit_their_block():
    seen = 0
    for path in documents():
        for b in blocks(path):
            if b.marker is None:
                continue
            seen += 1
            assert b.reason, f"{b.where()}: <!-- {b.marker}: ... --> needs a reason"
            if b.marker == "run":
                assert b.lang in SHELL, f"{b.where()}: `run` marks shell blocks (Python blocks always run)"
                for line in _lines(b.code):
                    line = line.split("#", 1)[0].strip()
                    assert not line or line.startswith("dytact "), f"{b.where()}: a run block holds only dytact lines"
    assert seen


def test_a_marker_must_be_right_before_its_block(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("<!-- not run: far away -->\n\ntext\n\n```python\nx = 1\n```\n\n<!-- not run -->\n```python\n```\n")
    first, second = blocks(page)
    assert first.marker is None
    assert (second.marker, second.reason) == ("not run", "")


# -- the static check ---------------------------------------------------------------
def test_the_command_check_finds_what_is_wrong():
    assert check_command("dytact eval --seeds 0 1 --report-only --out x") == []
    assert check_command("dytact eval --no-such-flag") == ["dytact eval: no option --no-such-flag"]
    assert check_command("dytact frobnicate --out x")[0].startswith("dytact: no subcommand 'frobnicate'")
    assert check_command("dytact import dexycb|hocap|nope SRC --out DIR") == [
        "dytact import: no subcommand 'nope' (has ['dexycb', 'hocap', 'manus'])"]
    assert check_command("dytact bag info BAG --bogus") == ["dytact bag info: no option --bogus"]
    assert check_command("dytact node fit --ros-args -p preset:=tiny") == []
    assert check_command("dytact node fly") == ["dytact node: no node 'fly'"]
    assert check_command("dytact fit CAP --out o [--frames a:b]") == ["dytact fit: no option --frames"]


def test_a_table_row_lends_its_command_to_the_flags_in_it(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("| `dytact eval` | the benchmark (`--seeds`, `--report-only`, `--bogus`) |\n")
    assert [c for _, c in commands(page)] == ["dytact eval", "dytact eval --seeds --report-only --bogus"]
    assert check_command(commands(page)[1][1]) == ["dytact eval: no option --bogus"]


@pytest.mark.parametrize("path", documents(), ids=lambda p: str(p.relative_to(ROOT)))
def test_documented_commands_match_the_parser(path):
    from dytact_nodes.cli import build_parser

    parser = build_parser()
    errors = [f"{where}: `{cmd}`: {e}" for where, cmd in commands(path) for e in check_command(cmd, parser)]
    assert not errors, "\n".join(errors)


def test_the_readme_documents_commands():
    assert len(commands(README)) >= 20


# -- running the examples -----------------------------------------------------------
def _runnable(path: Path) -> list[Block]:
    return [b for b in blocks(path) if b.marker != "not run" and (b.lang in PYTHON or b.marker == "run")]


def _run_shell(block: Block) -> None:
    """Each line through the `dytact` entry point's main(), in this process (a fresh one per line
    would add the seconds torch takes to import, five times over)."""
    from dytact_nodes.cli import main

    for line in _lines(block.code):
        line = line.split(" #", 1)[0].strip()
        if line:
            try:
                code = main(shlex.split(line)[1:])
            except SystemExit as exc:  # --help, and argparse's errors
                code = exc.code
            assert code == 0, f"{block.where()}: `{line}` exited {code}"


@pytest.mark.parametrize("path", [p for p in documents() if _runnable(p)], ids=lambda p: str(p.relative_to(ROOT)))
def test_examples_run_as_written(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for block in _runnable(path):
        if block.lang in PYTHON:
            code = compile(block.code, block.where(), "exec")
            exec(code, {"__name__": "__doc_example__"})
        else:
            _run_shell(block)


def test_every_python_example_is_run_or_says_why():
    for path in documents():
        for b in blocks(path):
            if b.lang in PYTHON:
                assert b in _runnable(path) or b.reason, b.where()


# -- the README's shape -------------------------------------------------------------
def test_the_readme_is_a_quickstart():
    lines = README.read_text().splitlines()
    assert len(lines) <= 350, f"README.md has {len(lines)} lines; the rest belongs in docs/"
    head = "\n".join(lines[:100])
    for needle in ("make demo", "make test", "## Python", "## Command line", "| `dytact fit CAPTURE --out DIR` |"):
        assert needle in head, needle
