"""`dytact process`: the stages over a bag, without DDS, into an output bag."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dytact_core.errors import BagError
from dytact_core.paths import atomic_output

from ..bag.capture import INIT_CLOUD, camera_topics, mano_topic
from ..bag.mcap import BagReader, BagWriter
from ..msg.convert import cloud_points, pointcloud_from_msg
from ..msg.definitions import TF_MESSAGE
from ..msg.frames import TF_STATIC, earliest_stamp, output_tf_static_cdr
from ..msg.outputs import (
    CONFIG_METADATA,
    CONTACT_CONFIG,
    FIT_CONFIG,
    HAND_MESH,
    SURFELS_HAND,
    SURFELS_OBJECT,
    config_msg,
    progress_text,
)
from .contact import ContactStage
from .fit import FitStage
from .frames import FrameAssembler
from .inputs import bag_inputs, input_type
from .published import Published
from .summary import RunSummary, input_frames, refuse_output, summarize


PROGRESS_PERIOD_S = 10.0  # seconds between `process`'s progress lines while a window fits


def progress_lines(log: Callable[[str], None], period: float) -> Callable[[dict], None]:
    """An `on_progress` for :class:`FitStage` that logs a line (step, loss, PSNR, ETA) every `period` seconds."""
    last = [time.monotonic()]

    def report(values: dict) -> None:
        now = time.monotonic()
        if now - last[0] >= period and values["step"] < values["iterations"]:
            last[0] = now
            log(progress_text(values))
    return report


def tf_static_source(reader: BagReader, cameras: tuple[str, ...]) -> tuple[list[Any], Any] | None:
    """The first extrinsics of each camera (in `cameras` order) and the object's initial points (N, 3);
    None when a camera has no extrinsics message (no frame can complete then, and `process` says so)."""
    extrinsics: dict[str, Any] = {}
    wanted = {camera_topics(c)["extrinsics"]: c for c in cameras}
    for m in reader.decoded(list(wanted)):
        extrinsics.setdefault(wanted[m.topic], m.msg)
        if len(extrinsics) == len(wanted):
            break
    points = np.zeros((0, 3))
    for m in reader.decoded([INIT_CLOUD]):
        points = cloud_points(pointcloud_from_msg(m.msg, where=INIT_CLOUD))
        break
    if len(extrinsics) < len(cameras):
        return None
    return [extrinsics[c] for c in cameras], points


def process(
    bag: str | Path,
    out: str | Path,
    config: Any,
    tau: float | None = None,
    log: Callable[[str], None] = print,
    epsilon_ns: int = 0,
) -> RunSummary:
    """Run the pipeline over `bag` without DDS and write the output topics to `out` (.mcap).

    The same stages as the nodes, on the same bytes, in the bag's order:
    deterministic for a fixed configuration (seed, threads). `out` must
    not exist; it is written beside itself and renamed into place when
    complete, so a failure leaves nothing that blocks a rerun. A bag
    with background plates (``/capture/<cam>/background``) has them go to
    the fitter, as ``estimate_contacts`` takes ``Capture.backgrounds``.
    Each window's fit health is in its ``/diagnostics`` status, and the
    summary's :attr:`~RunSummary.warnings` lists what it warns about.
    """
    t0 = time.perf_counter()
    out = Path(out)
    refuse_output(out)
    contact = ContactStage(config.tau if tau is None else tau, config.hand_model, config.mano_dir,
                           config.readout, config.readout_extent, config.readout_min_opacity, config.hand_readout,
                           config.vertex_values, config.readout_offset)
    fit = FitStage(config, on_window=log, on_progress=progress_lines(log, PROGRESS_PERIOD_S))
    with atomic_output(out, inputs=[bag]) as staged, BagReader(bag) as reader, BagWriter(staged) as writer:
        inputs = bag_inputs(reader)
        assembler = FrameAssembler(inputs, epsilon_ns=epsilon_ns)
        log(f"process {bag}: {len(inputs.cameras)} cameras, hands {list(inputs.sides)}, "
            f"masks {'on' if inputs.masks else 'off'}, background plates {'on' if inputs.backgrounds else 'off'}, "
            f"preset {config.preset}, {config.iterations} steps, "
            f"window {config.window} stride {config.stride or config.window}")

        def emit(published: Published) -> None:
            pending = {}
            for topic, msg, stamp in published.messages:
                writer.write(topic, msg, stamp)
                if topic in contact.inputs:
                    pending[topic] = msg
                    if len(pending) == len(contact.inputs):
                        more, _ = contact.add(pending[SURFELS_HAND], pending[SURFELS_OBJECT], stamp,
                                              pending.get(HAND_MESH))
                        for t, m, s in more.messages:
                            writer.write(t, m, s)
                        pending = {}

        for side in inputs.sides:
            writer.add_topic(mano_topic(side), input_type(mano_topic(side)))
        hand_poses = {mano_topic(side) for side in inputs.sides}
        configs = {FIT_CONFIG: config.to_dict(), CONTACT_CONFIG: contact.settings()}
        tf_static = tf_static_source(reader, inputs.cameras)
        writer.add_topic(TF_STATIC, TF_MESSAGE)
        first = True
        for m in reader.messages(inputs.all_topics()):
            if first:  # the settings and frames, latched, at the start of the stream
                for topic, values in configs.items():
                    writer.write(topic, config_msg(values), m.log_time_ns)
                    writer.add_metadata(CONFIG_METADATA[topic], {"json": config_msg(values).data})
                if tf_static is not None:
                    writer.write_raw(TF_STATIC, output_tf_static_cdr(*tf_static), earliest_stamp(tf_static[0]))
                first = False
            if m.topic in hand_poses:
                # The tracked hand poses go to the output too, so that it is self-contained.
                writer.write_raw(m.topic, bytes(m.data), m.log_time_ns)
            for frame, mano in assembler.add(m.topic, m.data):
                emit(fit.add(frame, mano, assembler))
        for frame, mano in assembler.finish():
            emit(fit.add(frame, mano, assembler))
        emit(fit.finish(assembler))
        if not fit.frames_published:
            raise BagError(f"{bag}: no complete frame (waiting for {assembler.waiting_for()})")
    return summarize(out, time.perf_counter() - t0, input_frames(bag))
