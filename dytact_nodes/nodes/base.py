"""What every DyTact node shares: declared, validated parameters and a clean ``main``.

A node lists its parameters as :class:`Param` (name, default, check,
description). :class:`DytactNode` declares them all in ``__init__`` and
registers a set-parameters callback that rejects a value failing its check
with a reason naming the parameter and the value, so a bad value fails at
start-up (an override) or on ``set_parameters`` alike.

:func:`run_node` is the body of every node's ``main``: it removes ROS
arguments before argparse, builds the node, spins a multi-threaded executor
until Ctrl-C, SIGTERM or the node says it is finished, and always shuts
down quietly (:func:`shut_down`: no callback runs once the node is closing,
nothing is logged to a context that is gone), closes the node (flushing its
output), destroys it and shuts rclpy down. Exit
codes: 0 done (or stopped with Ctrl-C / SIGTERM), 1 the node finished but
lost data or could not start the stream (:meth:`DytactNode.fail`: no frame,
dropped frames, nodes that never became ready; logged as an ERROR), 2 bad
parameters or input, or the node failed (:attr:`DytactNode.error`).

The start-up handshake (:mod:`dytact_nodes.nodes.ready`) is here too:
:meth:`DytactNode.announce_ready` says on ``/dytact/ready`` that the node
can take the stream once its subscriptions have matched their publishers.

Names: the code names topics as the contract does (``/dytact/surfels/hand``),
and that is how bags store them; on the wire a node creates every one of
them relative (:func:`wire_name`), so ``-r __ns:=/rig1`` or a remap moves the
whole pipeline, and its log lines print the resolved name
(:meth:`DytactNode.resolved`). Parameters: an override of a parameter the
node does not declare (``presset:=tiny``) stops it at start-up with the
closest declared name (:func:`undeclared_error`); a string parameter whose
choices are ``on``/``off`` takes the booleans YAML makes of ``-p masks:=off``.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter

LINGER_S = 1.0  # seconds a finished node keeps serving before it exits
ACK_TIMEOUT_S = 60.0  # seconds a node waits for its subscribers' acknowledgements before its end of stream


@dataclass(frozen=True)
class Param:
    """One declared parameter: `check(value)` returns an error text or None."""

    name: str
    default: Any
    description: str
    check: Callable[[Any], str | None] | None = None


def positive(v: Any) -> str | None:
    return None if v > 0 else "must be > 0"


def at_least(low: float) -> Callable[[Any], str | None]:
    return lambda v: None if v >= low else f"must be >= {low}"


def one_of(*choices: str) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if v in choices else f"must be one of {list(choices)}"

    check.choices = choices  # see switch_text
    return check


# ROS infrastructure topics rclpy itself names absolute; every other name a node creates goes relative.
GLOBAL_TOPICS = frozenset({"/clock", "/parameter_events", "/rosout"})
# Parameters rclpy reads itself, which a node never declares (QoS overrides of its publishers).
FOREIGN_PREFIXES = ("qos_overrides.",)


def wire_name(topic: str) -> str:
    """`topic` as a node creates it: a contract name (``/dytact/ready``) made relative (``dytact/ready``), so that
    the node's namespace and the remap rules apply to it; ROS's own (:data:`GLOBAL_TOPICS`) as they are."""
    return topic[1:] if topic.startswith("/") and topic not in GLOBAL_TOPICS else topic


def switch_text(spec: "Param", value: Any) -> Any:
    """`value` for a string parameter whose choices are on/off: YAML reads ``off`` and ``on`` (also ``false``,
    ``no``, ...) as booleans, so a boolean stands for "on" or "off"; anything else as it is."""
    choices = getattr(spec.check, "choices", ())
    if isinstance(value, bool) and isinstance(spec.default, str) and {"on", "off"} <= set(choices):
        return "on" if value else "off"
    return value


def undeclared_error(given: Sequence[str], declared: Sequence[str], also: Sequence[str] = ()) -> str | None:
    """The one-line error for the given parameter names that are neither `declared` (the node's own, which
    the error lists) nor in `also` (rclpy's, ``use_sim_time``), None when there is none."""
    import difflib

    unknown = [n for n in given if n not in declared and n not in also and not n.startswith(FOREIGN_PREFIXES)]
    if not unknown:
        return None
    parts = []
    for name in unknown:
        close = difflib.get_close_matches(name, declared, n=1, cutoff=0.6)
        parts.append(f"{name!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    return (f"unknown parameter{'s' if len(parts) > 1 else ''} {', '.join(parts)}; "
            f"declared: {', '.join(sorted(declared))}")


class DytactNode(Node):
    """A Node that declares `params` with their defaults and validates every change.

    Subclasses pass ``context=...``/``parameter_overrides=...``/``cli_args=...``
    through ``**kwargs``; :attr:`finished` is set when the node's job is done
    (``main`` then exits).
    """

    def __init__(self, name: str, params: Sequence[Param], **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self._params = {p.name: p for p in params}
        self.finished = threading.Event()
        self.error: str | None = None  # why the node gave up, if it did (exit 2)
        self.failure: str | None = None  # why the node's result is incomplete, if it is (exit 1)
        self.announcer = None
        self._outputs_matched = False  # see publish_outputs
        self._callbacks_stopped = threading.Event()  # see stop_callbacks
        self.add_on_set_parameters_callback(self._validate)
        from dytact_core.errors import ConfigError

        # Overrides rclpy holds for this node (-p, --params-file, parameter_overrides) that nothing declares
        # would be ignored in silence: `presset:=tiny` would run the cpu preset.
        problem = undeclared_error(list(self._parameter_overrides), [p.name for p in params], list(self._parameters))
        if problem:
            raise ConfigError(f"{self.get_name()}: {problem}")
        for p in params:
            default = Parameter.Type.STRING_ARRAY if p.default == [] else p.default
            # A float parameter takes an integer too (`-p rate:=2` arrives as an int), an on/off one a
            # boolean (`-p masks:=off`): typed by _validate instead of by rclpy, which would reject them.
            loose = isinstance(p.default, float) or switch_text(p, True) == "on"
            self.declare_parameter(p.name, default, ParameterDescriptor(
                description=p.description, dynamic_typing=loose,
                additional_constraints=f"{type_name(p.default)}, default {p.default!r}"))
        self._cross_check({p.name: self.param(p.name) for p in params})

    # -- callbacks that stop when the node does ----------------------------------------
    def create_timer(self, timer_period_sec: float, callback: Callable[[], Any], *args: Any, **kwargs: Any) -> Any:
        return super().create_timer(timer_period_sec, self._while_running(callback), *args, **kwargs)

    def create_subscription(self, msg_type: Any, topic: str, callback: Callable[[Any], Any], *args: Any,
                            **kwargs: Any) -> Any:
        return super().create_subscription(msg_type, wire_name(topic), self._while_running(callback), *args,
                                           **kwargs)

    def create_publisher(self, msg_type: Any, topic: str, *args: Any, **kwargs: Any) -> Any:
        return super().create_publisher(msg_type, wire_name(topic), *args, **kwargs)

    def resolved(self, topic: str) -> str:
        """The name contract topic `topic` has on the wire for this node: namespaced and remapped."""
        return self.resolve_topic_name(wire_name(topic))

    def graph_topics(self) -> dict[str, list[str]]:
        """Contract name -> types of the topics the graph has in this node's namespace (discovery).

        A topic remapped out of the namespace is not seen here: give its node the names instead."""
        ns = self.get_namespace().rstrip("/")
        return {name[len(ns):]: types for name, types in self.get_topic_names_and_types()
                if name.startswith(ns + "/")}

    def _while_running(self, callback: Callable[..., Any]) -> Callable[..., Any]:
        """`callback`, skipped once :meth:`stop_callbacks` was called or the context is shut down (SIGTERM).

        The executor's thread pool may start a callback it took before the
        node stopped; run on a destroyed node or a shut-down context it fails
        ("cannot use Destroyable because destruction was requested", "Failed
        to publish log message to rosout") on stderr at exit."""
        import functools

        @functools.wraps(callback)
        def guarded(*args: Any) -> Any:
            if self._callbacks_stopped.is_set() or not self.context.ok():
                return None
            return callback(*args)

        return guarded

    def stop_callbacks(self) -> None:
        """Run no timer or subscription callback from now on (before :meth:`close`; see :func:`shut_down`)."""
        self._callbacks_stopped.set()

    def param(self, name: str) -> Any:
        """A parameter's value (an unset string array reads as []; a float parameter given an int, a float)."""
        try:
            value = self.get_parameter(name).value
        except ParameterUninitializedException:
            return []
        spec = self._params.get(name)
        if spec is not None and isinstance(spec.default, float) and isinstance(value, int):
            return float(value)
        return switch_text(spec, value) if spec is not None else value

    def _validate(self, changes: list[Parameter]) -> SetParametersResult:
        for change in changes:
            spec = self._params.get(change.name)
            if spec is not None and isinstance(spec.default, float) and (
                    isinstance(change.value, bool) or not isinstance(change.value, (int, float))):
                reason = f"parameter {change.name!r} must be a number, got {change.value!r}"
                self.get_logger().error(reason)
                return SetParametersResult(successful=False, reason=reason)
            if spec is not None and isinstance(spec.default, str) and not isinstance(switch_text(spec, change.value),
                                                                                     str):
                reason = f"parameter {change.name!r} must be a string, got {change.value!r}"
                self.get_logger().error(reason)
                return SetParametersResult(successful=False, reason=reason)
            if spec is None or spec.check is None or change.value is None:
                continue
            value = float(change.value) if isinstance(spec.default, float) else switch_text(spec, change.value)
            problem = spec.check(value)
            if problem:
                reason = f"parameter {change.name!r} {problem}, got {change.value!r}"
                self.get_logger().error(reason)
                return SetParametersResult(successful=False, reason=reason)
        if hasattr(self, "_params_ready"):
            merged = {name: self.param(name) for name in self._params}
            merged.update({c.name: switch_text(self._params[c.name], c.value) if c.name in self._params else c.value
                           for c in changes})
            reason = self.check_together(merged)
            if reason:
                self.get_logger().error(reason)
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _cross_check(self, values: dict[str, Any]) -> None:
        from rclpy.exceptions import InvalidParameterValueException

        reason = self.check_together(values)
        if reason:
            raise InvalidParameterValueException("(several)", values, reason)
        self._params_ready = True

    def check_together(self, values: dict[str, Any]) -> str | None:
        """Checks that involve several parameters (e.g. stride <= window); None when fine."""
        return None

    def close(self) -> None:
        """Stop worker threads and flush outputs; called once before the node is destroyed."""

    def wait_acked(self, publishers: Mapping[str, Any], timeout: float) -> list[str]:
        """Block until every subscriber has acknowledged every message of `publishers` (topic -> Publisher),
        at most `timeout` seconds in all; returns the topics still unacknowledged.

        Nodes call this before their end-of-stream signal, so that the signal
        never overtakes data that DDS is still repairing (a reliable message
        lost on the way is sent again only at the writer's next heartbeat)."""
        from rclpy.duration import Duration

        deadline = time.monotonic() + timeout
        late = []
        for topic, pub in publishers.items():
            left = max(deadline - time.monotonic(), 0.0)
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                late.append(topic)
        return late

    def fail(self, reason: str) -> None:
        """The node is done but its result is incomplete: log `reason` as an ERROR; ``main`` exits 1."""
        self.get_logger().error(reason)
        self.failure = reason
        self.finished.set()

    def end_stream(self, publishers: Mapping[str, Any], end_pub: Any, stamp_ns: int, sender: str) -> None:
        """Publish this node's end of stream on `end_pub` once the subscribers of `publishers`
        acknowledged everything (at most ACK_TIMEOUT_S, then a warning naming the topics)."""
        from ..msg.outputs import end_of_stream_msg

        late = self.wait_acked(publishers, ACK_TIMEOUT_S)
        if late:
            self.get_logger().warning(f"end of stream sent before every subscriber acknowledged {', '.join(late)} "
                                      f"({ACK_TIMEOUT_S:g} s)")
        end_pub.publish(end_of_stream_msg(stamp_ns, sender))

    def run_worker(self, loop: Any, what: str) -> None:
        """Run a worker thread's `loop`; an exception there is a bug, not bad input: log it
        with its traceback, set :attr:`error` and finish (``main`` exits 2) rather than hang
        with a dead worker. Once the context is shut down (SIGTERM, Ctrl-C), a worker's next
        publish fails; that is the stop, not a crash, and it finishes quietly (logging it would
        only add "Failed to publish log message to rosout")."""
        try:
            loop()
        except Exception as exc:
            if not self.context.ok():
                self.finished.set()
                return
            import traceback

            self.error = f"the {what} worker crashed: {type(exc).__name__}: {exc}"
            self.get_logger().error(f"{self.error}\n{traceback.format_exc()}")
            self.finished.set()

    def publish_outputs(self, publishers: Mapping[str, Any], messages: Sequence[tuple]) -> None:
        """Publish `messages` ((topic, msg, ...) each) on `publishers` (topic -> Publisher).

        Before the first message the node waits, up to its ``output_wait``
        parameter, until every reader that said it is ready (``self.ready``, a
        :class:`dytact_nodes.nodes.ready.ReadyWatcher`) has matched these publishers on
        this side too; a warning names the topics still short."""
        if messages and not self._outputs_matched:
            short = self.ready.wait_for_readers(publishers, self.param("output_wait"))
            if short:
                self.get_logger().warning(f"publishing before every ready reader is matched: {', '.join(short)}")
            self._outputs_matched = True
        for topic, msg, *_ in messages:
            publishers[topic].publish(msg)

    def announce_ready(self, required: Mapping[str, Any], listed: Sequence[str] = ()) -> None:
        """Say on ``/dytact/ready`` that the node can take the stream, as soon as every subscription in
        `required` (topic -> Subscription) has matched a publisher; `listed` are further subscribed topics."""
        from .ready import ReadyAnnouncer

        self.announcer = ReadyAnnouncer(self, required, listed)
        timer = None

        def poll() -> None:
            if self.announcer.poll() and timer is not None:
                timer.cancel()

        timer = self.create_timer(0.1, poll)


def run_node(
    factory: Callable[..., DytactNode],
    argv: Sequence[str] | None,
    description: str,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    overrides: Callable[[argparse.Namespace], dict[str, Any]] | None = None,
    params: Sequence[Param] = (),
) -> int:
    """Parse `argv` (ROS arguments removed first), run the node until done or interrupted, clean up.

    `overrides` turns the options the user gave into parameter values; they
    take precedence over ``--ros-args -p`` values of the same parameter.
    """
    import rclpy
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    from rclpy.utilities import remove_ros_args

    from dytact_core.errors import DytactError

    argv = list(sys.argv if argv is None else argv)
    prog = argv[0] if argv else "node"
    try:
        plain = remove_ros_args(argv)[1:]
    except RCLError as exc:  # unparsable --ros-args (a -p value that is not YAML, an unknown flag)
        print(f"{prog}: error: bad ROS arguments: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    parser = argparse.ArgumentParser(prog=argv[0] if argv else None, description=description,
                                     epilog=parameters_help(params) if params else None,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    if add_arguments:
        add_arguments(parser)
    args = parser.parse_args(plain)
    params = overrides(args) if overrides else {}
    try:
        rclpy.init(args=argv)
    except RCLError as exc:  # unparsable --ros-args (a -p value that is not YAML, an unknown flag)
        print(f"{prog}: error: bad ROS arguments: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    node = None
    executor = None
    code = 0
    try:
        node = factory(parameter_overrides=[to_parameter(k, v) for k, v in params.items()])
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(node)
        while rclpy.ok() and not node.finished.is_set():
            executor.spin_once(timeout_sec=0.1)
        # Reliable delivery needs the writer alive until subscribers have acknowledged.
        linger = time.monotonic() + LINGER_S
        while rclpy.ok() and time.monotonic() < linger:
            executor.spin_once(timeout_sec=0.1)
        code = 2 if node.error else 1 if node.failure else 0
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except DytactError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        code = 2
    except ParameterException as exc:  # a parameter refused at start-up (range, type, a combination)
        print(f"{prog}: error: {parameter_error(exc)}", file=sys.stderr)
        code = 2
    finally:
        shut_down([node] if node is not None else [], executor)
        if rclpy.ok():
            rclpy.shutdown()
    return code


def shut_down(nodes: Sequence[DytactNode], executor: Any | None, wait: float = 5.0) -> None:
    """Stop `nodes` quietly: no callback starts any more, the executor finishes those running (at most
    `wait` seconds), then each node is closed (its output flushed, in the order given) and destroyed.

    rclpy's MultiThreadedExecutor hands each ready callback to a thread
    pool, and ``shutdown()`` leaves the pool alone: a callback queued there
    started after it, on the guard condition ``shutdown()`` had destroyed,
    and the recorder printed "The following exception was never retrieved:
    cannot use Destroyable because destruction was requested" at exit. So
    the pool is emptied first, while the guard condition is still there:
    :meth:`DytactNode.stop_callbacks` makes what it still starts return at
    once, and what runs is short. (Cancelling what it has not started
    leaves rclpy's coroutines "never awaited" instead.)"""
    for node in nodes:
        node.stop_callbacks()
    if executor is not None:
        pool = getattr(executor, "_executor", None)  # rclpy offers no public way to this ThreadPoolExecutor
        if pool is not None:
            pool.shutdown(wait=True)
        executor.shutdown(timeout_sec=wait)
    for node in nodes:
        node.close()
    for node in nodes:
        node.destroy_node()


def parameter_error(exc: Exception) -> str:
    """rclpy's parameter exception as one line: the reason our check gave, or rclpy's own text."""
    text = str(exc)
    if "Reason: " in text:
        text = text.split("Reason: ", 1)[1]
    return text.rsplit(": ", 1)[0] if ": " in text else text


def type_name(default: Any) -> str:
    """The ROS parameter type of a default value, as `--help` and the descriptors say it."""
    if isinstance(default, bool):
        return "bool"
    if isinstance(default, int):
        return "int"
    if isinstance(default, float):
        return "double"
    if isinstance(default, (list, tuple)):
        return "string[]"
    return "string"


def parameters_help(params: Sequence[Param]) -> str:
    """The parameter table that `--help` ends with."""
    rows = [(p.name, f"{type_name(p.default)}, default {p.default!r}", p.description) for p in params]
    width = max((len(n) for n, _, _ in rows), default=0)
    lines = ["parameters (--ros-args -p NAME:=VALUE, or a parameters YAML with --params-file):"]
    for name, kind, text in rows:
        lines.append(f"  {name:<{width}}  {kind}")
        lines.append(f"  {'':<{width}}    {text}")
    return "\n".join(lines)


def to_parameter(name: str, value: Any) -> Parameter:
    """A Parameter, with lists typed as string arrays (an empty list is otherwise a byte array)."""
    if isinstance(value, (list, tuple)):
        return Parameter(name, Parameter.Type.STRING_ARRAY, [str(v) for v in value])
    return Parameter(name, value=value)
