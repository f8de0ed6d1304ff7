"""`dytact replay`: the player, fitting, contact and recorder nodes over real DDS, in one process or one per node."""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable

from dytact_core.errors import BagError, ConfigError
from dytact_core.paths import atomic_output

from ..bag.mcap import BagReader
from ..stages.inputs import bag_inputs
from ..stages.summary import RunSummary, input_frames, refuse_output, summarize
from .wiring import NODE_NAMES, START_ORDER, node_parameters


def replay_arguments(config: Any, bag: str | Path, out: str | Path, tau: float | None = None,
                     rate: float = 1.0) -> dict[str, Any]:
    """The launch arguments (:data:`dytact_nodes.nodes.wiring.ARGUMENTS`) that run `config` over `bag` into `out`."""
    return {
        "bag": str(bag), "out": str(out), "record": True, "rate": float(rate), "preset": config.preset,
        "iterations": config.iterations, "window": config.window, "stride": config.stride, "device": config.device,
        "mano_dir": config.mano_dir or "", "seed": config.seed, "threads": config.threads,
        "overrides": _overrides_json(config), "tau": float(config.tau if tau is None else tau),
        "readout": config.readout, "readout_extent": float(config.readout_extent),
        "readout_min_opacity": float(config.readout_min_opacity), "hand_readout": config.hand_readout,
        "vertex_values": config.vertex_values, "readout_offset": float(config.readout_offset),
    }


def _overrides_json(config: Any) -> str:
    """The fields of `config` that differ from its preset (besides the node's own parameters), as JSON."""
    import json

    from dytact_core.fit import preset

    base = preset(config.preset).to_dict()
    mine = config.to_dict()
    own = {"preset", "iterations", "window", "stride", "device", "mano_dir", "hand_model", "seed", "threads"}
    diff = {}
    for key, value in mine.items():
        if key in own:
            continue
        if isinstance(value, dict):
            diff.update({f"{key}.{k}": v for k, v in value.items() if base[key].get(k) != v})
        elif base[key] != value:
            diff[key] = value
    return json.dumps(diff, sort_keys=True)


def _ros_args(params: dict[str, Any]) -> list[str]:
    import json

    args = ["--ros-args"]
    for key, value in params.items():
        text = json.dumps(value) if isinstance(value, (list, bool)) else str(value)
        if isinstance(value, str):
            # YAML would turn "on"/"off"/"" into booleans or null: quote every string.
            text = "'" + value.replace("'", "''") + "'"
        args += ["-p", f"{key}:={text}"]
    return args


def replay(
    bag: str | Path,
    out: str | Path,
    config: Any,
    tau: float | None = None,
    rate: float = 1.0,
    processes: bool = False,
    timeout: float = 3600.0,
    log: Callable[[str], None] = print,
) -> RunSummary:
    """Play `bag` to the fitting and contact nodes over DDS and record their outputs to `out`.

    One process with a MultiThreadedExecutor, or (``processes``) one
    process per node, with the parameters the launch file gives them
    (:func:`dytact_nodes.nodes.wiring.node_parameters` of :func:`replay_arguments`):
    the player starts once the other nodes have said they are ready
    (:mod:`dytact_nodes.nodes.ready`). Returns when the recorder has the whole
    stream (the end-of-stream signals have passed through every node) or
    raises :class:`BagError` after `timeout` seconds, or as soon as a node
    fails (a node that lost frames still passes the stream on; the summary
    counts them and names the nodes that reported it). The recorder writes a
    staging sibling of `out` as it goes, renamed to `out` when the run ends
    (:func:`dytact_core.paths.atomic_output`): a run that fails or times out
    leaves nothing, so nothing blocks a rerun; one stopped with Ctrl-C or
    SIGTERM keeps what was recorded, readable, with its summary and the
    metadata record ``dytact_interrupted``
    (:data:`dytact_nodes.nodes.recorder.INTERRUPTED_METADATA`) that says it is
    cut short (a rerun into it is refused with a line that says so); and a
    bag that appeared at `out` meanwhile (another run) is never replaced.

    Raises
    ------
    ConfigError
        `rate` or `timeout` is not a finite number > 0; before anything starts.
    BagError
        `out` exists, the bag lacks an input, or the run fails or times out.
    ConfigError
        Another bag appeared at `out` while this run recorded.
    """
    t0 = time.perf_counter()
    for name, value in (("rate", rate), ("timeout", timeout)):
        if not math.isfinite(value) or value <= 0:
            raise ConfigError(f"replay: --{name} {value!r} must be a finite number > 0")
    out = Path(out)
    refuse_interrupted(out)
    refuse_output(out)

    with BagReader(bag) as reader:
        inputs = bag_inputs(reader)
    log(f"replay {bag}: {len(inputs.cameras)} cameras, hands {list(inputs.sides)}, preset {config.preset}, "
        f"{config.iterations} steps, window {config.window} stride {config.stride or config.window}, "
        f"{'one process per node' if processes else 'one process'}")
    # The recorder writes a staging sibling that takes the place of `out` only when the run ends: a
    # failed run leaves nothing, and of two runs into one `out` exactly one wins. Stopped on purpose
    # (Ctrl-C, SIGTERM), what the recorder closed stays readable at `out`, marked as interrupted.
    with atomic_output(out, inputs=[bag], keep_on=(KeyboardInterrupt,)) as staged:
        params = node_parameters(replay_arguments(config, bag, staged, tau, rate))
        if processes:
            reported = _replay_processes(params, timeout, log)
        else:
            reported = _replay_one_process(params, timeout, log)
    summary = summarize(out, time.perf_counter() - t0, input_frames(bag))
    summary.node_reports = reported
    return summary


def refuse_interrupted(out: Path) -> None:
    """An earlier replay into `out` that was interrupted left its partial bag: say so (its rerun cannot start)."""
    from .recorder import INTERRUPTED_METADATA

    if not out.is_file():
        return
    try:
        with BagReader(out) as reader:
            mark = reader.metadata().get(INTERRUPTED_METADATA)
    except BagError:
        return  # not a bag that says so: refuse_output names it
    if mark is not None:
        raise BagError(f"{out}: output exists already: the partial bag of an interrupted run "
                       f"({mark.get('reason', '?')}, {mark.get('messages', '?')} messages); remove it to rerun")


def _replay_one_process(params: dict[str, dict], timeout: float, log: Callable[[str], None]) -> dict[str, str]:
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from dytact_core.errors import FitError

    from .base import shut_down, to_parameter
    from .contact import ContactNode
    from .fit import FitNode
    from .player import PlayerNode
    from .recorder import RecorderNode

    context = rclpy.Context()
    rclpy.init(context=context)
    nodes = []
    recorder = None
    executor = None
    try:
        def overrides(p: dict) -> list:
            return [to_parameter(k, v) for k, v in p.items()]

        # In the launch file's order; the player waits until the others say they are ready.
        recorder = RecorderNode(context=context, parameter_overrides=overrides(params["record"]))
        nodes.append(recorder)
        nodes.append(ContactNode(context=context, parameter_overrides=overrides(params["contact"])))
        fit = FitNode(context=context, parameter_overrides=overrides(params["fit"]), on_window=log)
        nodes.append(fit)
        player = PlayerNode(context=context, parameter_overrides=overrides(params["play"]))
        nodes.append(player)
        executor = MultiThreadedExecutor(num_threads=4, context=context)
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + timeout
        while not recorder.done.is_set():
            if not context.ok():
                raise KeyboardInterrupt  # Ctrl-C or SIGTERM: rclpy's handler shut the context down
            if time.monotonic() > deadline:
                raise BagError(f"replay: no end of stream after {timeout:.0f} s "
                               f"(recorder has {recorder.count} messages)")
            executor.spin_once(timeout_sec=0.1)
            if fit.error:
                raise FitError(f"replay: the fitting node failed: {fit.error}")
            failed = [node for node in nodes if node.error]
            if failed:
                raise BagError(f"replay: the {failed[0].get_name()} node failed: {failed[0].error}")
            if player.failure:
                raise BagError(f"replay: {player.failure}")
        return {node.get_name(): node.failure for node in nodes if node.failure}
    except KeyboardInterrupt as exc:
        if recorder is not None:  # its bag says what cut it short
            recorder.stopped_by = signal.Signals(getattr(exc, "signum", signal.SIGINT)).name
        raise
    finally:
        # The recorder first: whatever happens to the others, its bag gets its summary.
        shut_down(nodes, executor)
        if context.ok():
            rclpy.shutdown(context=context)


def node_command(name: str, params: dict[str, Any]) -> list[str]:
    """The command line that runs node `name` (play, fit, contact, record) with `params`."""
    return [sys.executable, "-m", "dytact_nodes.cli", "node", name, *_ros_args(params)]


def _replay_processes(params: dict[str, dict], timeout: float, log: Callable[[str], None]) -> dict[str, str]:
    """Start the nodes in the launch file's order, wait for the recorder; fail fast when a node fails.

    Exit code 1 of the fitting or contact node means it lost frames but
    passed the stream on: the run goes on, and the node is reported. Any
    other failure (the player not getting the nodes ready, a node refusing
    its parameters) ends the run with a BagError naming the node."""
    procs: dict[str, subprocess.Popen] = {}
    reported: dict[str, str] = {}
    try:
        for name in START_ORDER:
            procs[name] = subprocess.Popen(node_command(name, params[name]))
        deadline = time.monotonic() + timeout
        while procs["record"].poll() is None:
            for name, p in procs.items():
                code = p.poll()
                if code in (None, 0) or name in reported:
                    continue
                if code == 1 and name in ("fit", "contact"):
                    reported[NODE_NAMES[name]] = "lost frames (exit 1; its log says which)"
                    continue
                raise BagError(f"replay --processes: the {NODE_NAMES[name]} node exited with code {code} "
                               "(its log is above)")
            if time.monotonic() > deadline:
                raise BagError(f"replay --processes: the recorder saw no end of stream after {timeout:.0f} s")
            time.sleep(0.1)
        code = procs["record"].returncode
        if code not in (0, 1):
            raise BagError(f"replay --processes: the recorder exited with code {code}")
        if code == 1:
            reported[NODE_NAMES["record"]] = "an incomplete stream (exit 1; its log says what)"
        for name, p in procs.items():
            try:
                code = p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                raise BagError(f"replay --processes: the {NODE_NAMES[name]} node did not exit after the stream "
                               "ended") from None
            if code == 1 and name in ("fit", "contact"):
                reported.setdefault(NODE_NAMES[name], "lost frames (exit 1; its log says which)")
            elif code != 0 and name != "record":
                raise BagError(f"replay --processes: the {NODE_NAMES[name]} node exited with code {code}")
        return reported
    finally:
        _stop(procs.values())


def _stop(procs: Iterable[subprocess.Popen], grace: float = 5.0) -> None:
    """SIGTERM every process still running, then SIGKILL what does not exit within `grace` seconds.

    SIGTERM, not SIGINT: a node stops on either the same way, but a replay
    started in the background by a shell has SIGINT ignored, and so do the
    nodes it starts."""
    procs = [p for p in procs if p.poll() is None]
    for p in procs:
        p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=grace)
