"""How the DyTact nodes are wired when they run as separate nodes: the one place that
``ros2 launch dytact_ros dytact.launch.py``, ``dytact replay`` (both modes) and the tests read.

    from dytact_nodes.nodes.wiring import node_parameters
    params = node_parameters({"bag": "bags/sample.mcap", "out": "/tmp/out.mcap", "preset": "tiny"})
    params["fit"]       # the fitting node's parameters, typed: {"preset": "tiny", "window": 8, ...}
    list(params)        # the nodes that run, in start-up order: record, contact, fit, play

:data:`ARGUMENTS` are the launch arguments (``name:=value``), with their
defaults and types; :func:`node_parameters` turns their values (strings
from the command line, or typed values) into each node's parameters.

With a bag, the inputs are read from it: the fitting node gets the camera
names, hand sides, masks on/off and background plates on/off (nothing left
to discover), the player plays exactly those topics (the plates among them), the recorder also records the tracked hand
poses, and the fitting and contact nodes are ``one_shot`` (they exit after the
bag). Without a bag there is no player, and the fitting node discovers its
inputs from the graph (a live rig); the fitting and contact nodes then run one
sequence after another (docs/live_rig.md).

The player waits, before its first message, for every other node that runs
to say it is ready (:mod:`dytact_nodes.nodes.ready`), for at most
``ready_timeout`` seconds.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from dytact_core.errors import ConfigError

START_ORDER = ("record", "contact", "fit", "play")
# Every node's parameters with their defaults and descriptions, as a ROS parameters
# file (``ros__parameters``); the launch file loads it first. :func:`parameters_yaml` makes it.
PARAMS_FILE = Path(__file__).parents[1] / "params.yaml"
_PARAM_MODULES = {"record": "recorder", "contact": "contact", "fit": "fit", "play": "player"}
NODE_NAMES = {"record": "dytact_recorder", "contact": "dytact_contact", "fit": "dytact_fit", "play": "dytact_player"}
EXECUTABLES = {"record": "recorder", "contact": "contact", "fit": "fit", "play": "player"}  # dytact_ros entry points


@dataclass(frozen=True)
class Argument:
    """One launch argument: its name, default (which also gives its type) and description."""

    name: str
    default: Any
    description: str

    @property
    def text(self) -> str:
        """The default as a launch argument string."""
        if isinstance(self.default, bool):
            return "true" if self.default else "false"
        return str(self.default)


ARGUMENTS = (
    Argument("bag", "", "bag to play ('' : no player; the fitting node discovers its inputs from the graph)"),
    Argument("out", "dytact_contacts.mcap", "bag the recorder writes (must not exist)"),
    Argument("record", True, "run the recorder"),
    Argument("rate", 1.0, "playback speed factor (> 0)"),
    Argument("ready_timeout", 120.0, "seconds the player waits for the other nodes to be ready (0: no limit)"),
    Argument("preset", "cpu", "fitting preset: paper | cpu | tiny"),
    Argument("iterations", 0, "steps per window (0: the preset's)"),
    Argument("window", 8, "frames per window"),
    Argument("stride", 0, "frames between window starts (0: equal to window)"),
    Argument("device", "cpu", "torch device"),
    Argument("mano_dir", "", "folder with MANO_*.pkl ('' : the built-in procedural hand)"),
    Argument("seed", 0, "random seed of the fit"),
    Argument("threads", 0, "torch threads of the fitting node (0: the preset's; cpu and tiny use 1)"),
    Argument("overrides", "{}", "JSON object of further FitConfig fields, e.g. {\"density.enabled\": false}"),
    Argument("tau", 0.004, "contact threshold in metres (> 0)"),
    Argument("readout", "disks", "contact readout: disks | centres"),
    Argument("readout_extent", 1.0, "disk radius in standard deviations of the surfel"),
    Argument("readout_min_opacity", 0.1, "object surfels fainter than this are left out"),
    Argument("hand_readout", "mesh", "hand side of the readout: mesh (the fitted hand mesh) | surfels"),
    Argument("vertex_values", "corners", "a vertex's contact: corners (at the vertex) | faces (mean over its faces)"),
    Argument("readout_offset", 0.001, "metres taken off every readout distance (>= 0, below tau)"),
)
_BY_NAME = {a.name: a for a in ARGUMENTS}
_TRUE, _FALSE = {"true", "1", "yes", "on"}, {"false", "0", "no", "off"}


def _typed(arg: Argument, value: Any) -> Any:
    """`value` (a launch string or a typed value) as the type of `arg`'s default, or a ConfigError."""
    kind = type(arg.default)
    bad = ConfigError(f"launch argument {arg.name!r} must be {_KIND_WORDS[kind]}, got {value!r}")
    if isinstance(value, str) and kind is not str:
        text = value.strip().lower()
        if kind is bool:
            if text not in _TRUE | _FALSE:
                raise bad
            return text in _TRUE
        try:
            return kind(float(text)) if kind is float else int(text)
        except ValueError:
            raise bad from None
    if kind is bool and not isinstance(value, bool):
        raise bad
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise bad
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        return float(value)
    if kind is str and not isinstance(value, str):
        raise bad
    return value


_KIND_WORDS = {str: "a string", bool: "true or false", int: "an integer", float: "a number"}


def resolve_arguments(arguments: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Every launch argument's value: the defaults, with `arguments` typed and checked on top."""
    arguments = dict(arguments or {})
    unknown = sorted(set(arguments) - set(_BY_NAME))
    if unknown:
        raise ConfigError(f"unknown launch argument(s) {unknown}; known: {sorted(_BY_NAME)}")
    return {a.name: _typed(a, arguments[a.name]) if a.name in arguments else a.default for a in ARGUMENTS}


def node_parameters(arguments: Mapping[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    """Role (``record``, ``contact``, ``fit``, ``play``; in start-up order, only those that run) ->
    that node's parameters, for the launch arguments `arguments` (missing ones: their defaults).

    Raises ConfigError for an argument of the wrong type, BagError for a bag
    that is missing or lacks the DyTact inputs.
    """
    from ..bag.capture import mano_topic
    from ..msg.outputs import OUTPUT_TOPICS

    a = resolve_arguments(arguments)
    inputs = None
    if a["bag"]:
        from ..bag.mcap import BagReader
        from ..stages.inputs import bag_inputs

        with BagReader(a["bag"]) as reader:
            inputs = bag_inputs(reader)
    params: dict[str, dict[str, Any]] = {}
    if a["record"]:
        # A live rig's recorder records sequence after sequence, until stopped.
        record = {"out": a["out"], "stop_on_end": inputs is not None}
        if inputs is not None:
            # The tracked hand poses too: the output bag is then self-contained (dytact export).
            record["topics"] = list(OUTPUT_TOPICS) + [mano_topic(side) for side in inputs.sides]
        params["record"] = record
    params["contact"] = {"tau": a["tau"], "hand_model": "mano" if a["mano_dir"] else "procedural",
                         "mano_dir": a["mano_dir"], "readout": a["readout"], "readout_extent": a["readout_extent"],
                         "readout_min_opacity": a["readout_min_opacity"], "hand_readout": a["hand_readout"],
                         "vertex_values": a["vertex_values"], "readout_offset": a["readout_offset"],
                         "one_shot": inputs is not None}
    fit = {k: a[k] for k in ("preset", "iterations", "window", "stride", "device", "mano_dir", "seed", "threads",
                             "overrides")}
    fit["one_shot"] = inputs is not None
    if inputs is not None:
        fit.update(cameras=list(inputs.cameras), hands=list(inputs.sides), masks="on" if inputs.masks else "off",
                   backgrounds="on" if inputs.backgrounds else "off")
    params["fit"] = fit
    if inputs is not None:
        params["play"] = {"bag": a["bag"], "rate": a["rate"], "topics": inputs.all_topics(),
                          "wait_for_nodes": [NODE_NAMES[r] for r in START_ORDER if r in params],
                          "ready_timeout": a["ready_timeout"]}
    return params


__all__ = ["ARGUMENTS", "Argument", "EXECUTABLES", "NODE_NAMES", "START_ORDER", "node_parameters",
           "resolve_arguments"]


def parameters_yaml() -> str:
    """The text of :data:`PARAMS_FILE`: per node, every parameter at its default, described in a comment."""
    import yaml

    lines = ["# DyTact node parameters at their defaults (ROS 2 parameters file). Copy it, change",
             "# what you need, and pass it to a node with `--ros-args --params-file FILE`; the",
             "# launch file loads this one before the launch arguments' values.",
             "# Made by dytact_nodes.nodes.wiring.parameters_yaml(); a test keeps it in step with the nodes."]
    for role in START_ORDER:
        params = importlib.import_module(f"dytact_nodes.nodes.{_PARAM_MODULES[role]}").PARAMS
        lines += ["", f"{NODE_NAMES[role]}:", "  ros__parameters:"]
        for p in params:
            lines.append(f"    # {p.description}")
            if p.default == []:  # ROS cannot type an empty list: left out, empty unless set
                lines.append(f"    # {p.name}: [a, b]  (string[], empty by default)")
                continue
            value = yaml.safe_dump(p.default, default_flow_style=True, width=1000)
            lines.append(f"    {p.name}: {value.removesuffix(chr(10)).removesuffix('...').strip()}")
    return "\n".join(lines) + "\n"
