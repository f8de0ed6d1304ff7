"""Chunk planning and reconciliation (dytact_core.chunks): every frame owned once, the earlier chunk wins."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import dytact_core
from dytact_core.chunks import Chunk, ChunkResult, merge_chunks, plan_chunks
from dytact_core.contact import ContactAccumulator, InstantContact
from dytact_core.errors import ConfigError, FitError


@pytest.mark.parametrize("frames", [1, 2, 5, 7, 10, 33])
@pytest.mark.parametrize("chunk,overlap", [(1, 0), (3, 0), (3, 1), (4, 2), (5, 4), (40, 3)])
def test_plan_covers_every_frame_once(frames, chunk, overlap):
    plan = plan_chunks(frames, chunk, overlap)
    owned = [j for c in plan for j in c.owned]
    assert owned == list(range(frames))  # no frame lost, none twice
    assert plan[0].start == 0 and plan[-1].stop == frames
    for a, b in zip(plan, plan[1:]):
        assert b.start == a.start + chunk - overlap  # chunks start chunk - overlap apart
        assert b.own_start == a.stop  # the earlier chunk wins the overlap
        assert b.start <= b.own_start < b.stop
    assert all(c.stop - c.start <= chunk for c in plan)


def test_plan_errors():
    with pytest.raises(ConfigError, match=r"field 'overlap' must be in \[0, chunk=4\), got 4"):
        plan_chunks(10, 4, 4)
    with pytest.raises(ConfigError, match=r"field 'chunk' must be >= 1, got 0"):
        plan_chunks(10, 0)
    with pytest.raises(ConfigError, match=r"no frames"):
        plan_chunks(0, 4)


def _part(chunk: Chunk, frames: list[int], faces: np.ndarray, rng) -> ChunkResult:
    maps, instant = [], []
    for j in frames:
        values = np.where(rng.random(len(faces) * 2) < 0.3, rng.random(len(faces) * 2), 0.0)
        acc = ContactAccumulator(faces, 4, "right")
        acc.add(np.repeat(np.arange(len(faces)), 2), values)
        maps.append({"right": (acc.per_face.copy(), acc.per_vertex.copy())})
        instant.append({"right": InstantContact(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                                                "right", np.zeros(0, np.int64), stamp_ns=j)})
    return ChunkResult(chunk, frames, instant, maps, {"right": faces}, {"right": 4})


def test_merge_sums_owned_frames_in_order_and_refuses_gaps():
    faces = np.array([[0, 1, 2], [1, 2, 3]])
    rng = np.random.default_rng(0)
    plan = plan_chunks(7, 4, 2)  # [0, 4) owns 0-3, [2, 6) owns 4-5, [4, 7) owns 6
    parts = [_part(c, list(c.owned), faces, rng) for c in plan]
    merged = merge_chunks(parts, np.arange(7))
    assert [f["right"].stamp_ns for f in merged.instant] == list(range(7))
    assert merged.owner.tolist() == [0, 0, 0, 0, 1, 1, 2]
    want = ContactAccumulator(faces, 4, "right")
    for p in parts:
        for per_face, per_vertex in (m["right"] for m in p.maps):
            want.per_face += per_face
            want.per_vertex += per_vertex
            want.frames_in_contact += per_vertex > 0
    acc = merged.accumulated["right"]
    assert acc.num_frames == 7
    np.testing.assert_array_equal(acc.per_vertex, want.per_vertex)
    np.testing.assert_array_equal(acc.frames_in_contact, want.frames_in_contact)
    # Each frame's own vertex map, in frame order (what contacts.npz keeps as {s}/vertex_contact).
    np.testing.assert_array_equal(acc.per_frame_vertex, [m["right"][1] for p in parts for m in p.maps])

    with pytest.raises(FitError, match=r"lost \[4, 5\]"):
        merge_chunks([parts[0], parts[2]], np.arange(7))
    doubled = _part(plan[1], [3, 4, 5], faces, rng)
    with pytest.raises(FitError, match=r"more than once \[3\]"):
        merge_chunks([parts[0], doubled, parts[2]], np.arange(7))


def test_core_never_imports_ray_and_the_batch_modules_only_when_they_run():
    core = Path(dytact_core.__file__).parent
    for path in core.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] == "ray" for n in names), f"{path} imports ray"
    code = "import sys, dytact_nodes.batch, dytact_nodes.cli.batch; print(sorted({'ray', 'torch'} & set(sys.modules)))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0 and res.stdout.strip() == "[]", res.stderr or res.stdout


def test_resources_map_to_the_fits_threads():
    import numba

    from dytact_nodes.batch import Resources, eta_seconds, fit_options, parse_resources, task_config

    res = parse_resources(["num_cpus=2,bigmem=1", "num_gpus=0"])
    assert res == Resources(2.0, 0.0, {"bigmem": 1.0}) and res.threads == 2
    assert res.ray_options() == {"num_cpus": 2.0, "num_gpus": 0.0, "resources": {"bigmem": 1.0}}
    for bad, match in ((["num_cpus"], "expects KEY=VALUE"), (["num_cpus=-1"], "must be finite and >= 0"),
                       (["num_cpus=0"], "neither CPUs nor GPUs")):
        with pytest.raises(ConfigError, match=match):
            parse_resources(bad)
    before = numba.get_num_threads()
    try:
        # "paper" leaves torch's threads unset (0): they become the task's CPUs; "tiny" pins one.
        options, config = task_config(fit_options("paper"), Resources(num_cpus=2))
        assert config.threads == 2 and "threads=2" in options["set"] and config.device == "cpu"
        assert numba.get_num_threads() == min(2, numba.config.NUMBA_NUM_THREADS)
        _, config = task_config(fit_options("tiny"), Resources(num_cpus=2))
        assert config.threads == 1
    finally:
        numba.set_num_threads(before)
    assert eta_seconds(2, [], []) is None
    assert eta_seconds(2, [4.0, 1.0], [10.0, 6.0]) == pytest.approx(((8 - 4) + (8 - 1) + 2 * 8) / 2)
