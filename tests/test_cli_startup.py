"""`dytact --help`, `dytact --version` and argument errors never import the heavy modules.

Checked in a fresh interpreter by what is in sys.modules, not by timing
(bench/cli_startup.py prints the times): torch alone takes about a second
to import, and a subcommand's help used to wait for it.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "numpy", "scipy", "numba", "rclpy", "cv2", "ray", "trimesh")

PROBE = """
import json, sys
from dytact_nodes.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "loaded": sorted(m for m in %r if m in sys.modules)}), file=sys.stderr)
""" % (HEAVY,)


def _probe(*argv: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", PROBE, *argv], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=120)
    return json.loads(done.stderr.strip().splitlines()[-1])


def _commands() -> list[str]:
    from dytact_nodes.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return sorted(sub.choices)


@pytest.mark.parametrize("argv", [("--help",), ("--version",), ("fit", "--help"), ("fit", "capture"),
                                  ("process", "--help"), ("no-such-command",)])
def test_help_and_argument_errors_import_nothing_heavy(argv):
    out = _probe(*argv)
    assert out["code"] == (0 if argv[-1] in ("--help", "--version") else 2)
    assert out["loaded"] == [], f"dytact {' '.join(argv)} imported {out['loaded']}"


def test_every_subcommand_help_imports_nothing_heavy():
    for command in _commands():
        out = _probe(command, "--help")
        assert (out["code"], out["loaded"]) == (0, []), (command, out)


def test_the_probe_sees_a_lazy_name_load_torch():
    """The check above can fail: the first use of a lazily loaded name imports torch."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    code = PROBE.replace("from dytact_nodes.cli import main",
                         "from dytact_nodes.cli import main\nimport dytact_core.fit\ndytact_core.fit.preset")
    done = subprocess.run([sys.executable, "-c", code, "--version"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
    assert "torch" in json.loads(done.stderr.strip().splitlines()[-1])["loaded"]


def test_lazy_names_are_the_submodules_own():
    import dytact_core.fit as fit
    from dytact_core.fit import checkpoint, config, data, model, state, views, window

    owners = {"checkpoint": checkpoint, "config": config, "data": data, "model": model, "state": state,
              "views": views, "window": window}
    for name in fit.__all__:
        owner = owners[fit._EXPORTS[name]]
        assert getattr(fit, name) is getattr(owner, name), name
    with pytest.raises(AttributeError, match="no_such_name"):
        fit.no_such_name


def test_version_matches_the_package():
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "dytact_nodes.cli", "--version"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout.strip()) == (0, f"dytact {version}")
