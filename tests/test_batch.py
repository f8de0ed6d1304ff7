"""`dytact batch` on a local Ray cluster (2 CPUs): outputs equal `dytact fit`'s, resume, retries, chunks."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

ray = pytest.importorskip("ray")

from dytact_core.capture import load_capture, save_capture  # noqa: E402
from dytact_core.chunks import contact_difference  # noqa: E402
from dytact_core.export import contacts_from_arrays, load_contacts  # noqa: E402
from dytact_core.synth import SynthConfig, generate_capture  # noqa: E402
from dytact_nodes.batch import fit_many, fit_options, run_capture  # noqa: E402
from dytact_nodes.cli import main  # noqa: E402

# Windows of 2 frames, so a chunk's windows are warm-started in order; 3 steps each. The solid
# background: an estimated one depends on the frames a chunk sees, and the first chunk is compared
# with the sequential fit exactly.
FIT_ARGS = ["--preset", "tiny", "--iterations", "3", "--window", "2", "--set", "background_model=solid"]
OPTIONS = fit_options("tiny", {"background_model": "solid"}, iterations=3, window=2)
NAMES = ("c0", "c1", "c2")


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("captures")
    out = {}
    for i, name in enumerate(NAMES[:2]):
        cap = generate_capture(SynthConfig(views=2, heldout_views=1, frames=5, width=48, height=48, seed=i))
        out[name] = save_capture(cap, root / name)
    out["c2"] = shutil.copytree(out["c0"], root / "c2")  # a third capture, without synthesizing one
    return out


@pytest.fixture(scope="module")
def sequential(captures, tmp_path_factory) -> dict[str, Path]:
    """What `dytact fit` writes for c0 and c1, one after another."""
    root = tmp_path_factory.mktemp("sequential")
    for name in NAMES[:2]:
        assert main(["fit", str(captures[name]), "--out", str(root / name), *FIT_ARGS]) == 0
    return {name: root / name for name in NAMES[:2]}


@pytest.fixture(scope="module")
def cluster():
    # Workers at the test's priority (Ray's default lowers them by 15: starved on a shared machine).
    before = os.environ.get("RAY_worker_niceness")
    os.environ["RAY_worker_niceness"] = "0"
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield
    ray.shutdown()
    if before is None:
        os.environ.pop("RAY_worker_niceness")
    else:
        os.environ["RAY_worker_niceness"] = before


@pytest.fixture(scope="module")
def batch_out(cluster, captures, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("batch") / "fits"
    report = fit_many([captures[n] for n in NAMES[:2]], out, options=OPTIONS, max_retries=0, progress=False)
    assert report.done == list(NAMES[:2]) and not report.failed
    return out


def _same_fit(a: Path, b: Path) -> None:
    """Two fit folders hold the same arrays (exactly), checkpoint tensors and summary (timings aside)."""
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
    ca, cb = load_contacts(a / "contacts.npz"), load_contacts(b / "contacts.npz")
    assert ca.keys() == cb.keys()
    for k in ca:
        np.testing.assert_array_equal(ca[k], cb[k], err_msg=k)
    ka = torch.load(a / "checkpoint.pt", weights_only=True)
    kb = torch.load(b / "checkpoint.pt", weights_only=True)
    # The process's global numpy and Python RNG states, which the fit never seeds nor draws from:
    # they differ between any two `dytact fit` runs too. Everything else is equal.
    for k in ("numpy_rng", "python_rng"):
        ka.pop(k), kb.pop(k)
    _same_tree(ka, kb, "checkpoint")
    sa, sb = (json.loads((p / "summary.json").read_text()) for p in (a, b))
    for s in (sa, sb):
        s.pop("fit_seconds"), s.pop("fit_seconds_per_frame")
    assert sa == sb


def _same_tree(a, b, where: str) -> None:
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _same_tree(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same_tree(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and where.endswith("fit_seconds"):
        pass
    else:
        assert a == b, where


def test_batch_equals_sequential_fits_and_skips_them_after(batch_out, sequential, captures):
    done = NAMES[:2]
    for name in done:
        _same_fit(batch_out / name, sequential[name])
    assert not [p for p in batch_out.iterdir() if p.name.endswith(".partial")]
    stamps = {n: (batch_out / n / "summary.json").stat().st_mtime_ns for n in done}
    report = fit_many([captures[n] for n in done], batch_out, options=OPTIONS, progress=False)
    assert report.skipped == list(done) and not report.done
    assert stamps == {n: (batch_out / n / "summary.json").stat().st_mtime_ns for n in done}
    # The same folder with other settings is refused, not silently kept or replaced.
    other = fit_many([captures["c0"]], batch_out, options=fit_options("tiny", iterations=4, window=2),
                     progress=False)
    assert other.failed == ["c0"] and "field 'config' differs" in other.captures[0].error


def test_resume_after_a_kill_redoes_only_unfinished(batch_out, sequential, captures, tmp_path):
    out = tmp_path / "fits"
    shutil.copytree(batch_out, out)
    # What a run killed midway leaves: c0 finished, c1 half-written in its staging folder, c2 not started.
    partial = out / ".c1.k1ll3d_x.partial"
    shutil.move(out / "c1", partial)
    (partial / "c1" / "summary.json").unlink(missing_ok=True)
    inode = (out / "c0" / "contacts.npz").stat().st_ino
    report = fit_many([captures[n] for n in NAMES], out, options=OPTIONS, max_retries=0, progress=False)
    assert report.skipped == ["c0"] and report.done == ["c1", "c2"]
    assert (out / "c0" / "contacts.npz").stat().st_ino == inode
    assert not partial.exists()
    _same_fit(out / "c1", sequential["c1"])
    c2, c0 = load_contacts(out / "c2" / "contacts.npz"), load_contacts(sequential["c0"] / "contacts.npz")
    assert all(np.array_equal(c2[k], c0[k]) for k in c0)  # c2 is a copy of c0


def test_injected_failure_is_retried_then_reported_without_stopping_others(cluster, captures, tmp_path):
    out, attempts = tmp_path / "fits", tmp_path / "attempts"
    attempts.mkdir()

    def flaky(source, out_dir, name, *rest):
        (attempts / f"{name}.{len(list(attempts.glob(name + '.*')))}").touch()
        if name == "c1":
            raise RuntimeError(f"injected failure in {name}")
        return run_capture(source, out_dir, name, *rest)

    report = fit_many([captures["c0"], captures["c1"]], out, options=OPTIONS, max_retries=1, progress=False,
                      runner=flaky)
    assert report.done == ["c0"] and report.failed == ["c1"]
    failed = report.captures[1]
    assert "injected failure in c1" in failed.error and failed.attempts == 2
    assert len(list(attempts.glob("c1.*"))) == 2 and len(list(attempts.glob("c0.*"))) == 1
    assert (out / "c0" / "summary.json").is_file() and not (out / "c1").exists()
    saved = json.loads(report.report_path.read_text())
    assert [c["status"] for c in saved["captures"]] == ["done", "failed"]


def test_chunks_cover_every_frame_once_and_stay_near_the_sequential_fit(cluster, captures, sequential, tmp_path):
    out = tmp_path / "fits"
    report = fit_many([captures["c0"]], out, options=OPTIONS, chunk=4, overlap=2, max_retries=0, progress=False)
    assert report.done == ["c0"], report.captures[0].error
    summary = json.loads((out / "c0" / "summary.json").read_text())
    chunks = summary["chunked"]["chunks"]
    assert [(c["start"], c["stop"], c["own_start"]) for c in chunks] == [(0, 4, 0), (2, 5, 4)]
    # Chunk 1's windows are the sequential fit's windows, relative to its start: [2, 4), [4, 5).
    assert chunks[1]["windows"] == [[2, 4], [4, 5]]
    got, want = load_contacts(out / "c0" / "contacts.npz"), load_contacts(sequential["c0"] / "contacts.npz")
    np.testing.assert_array_equal(got["stamps_ns"], load_capture(captures["c0"], load_gt=False).stamps_ns)
    gi, ga = contacts_from_arrays(got)
    wi, wa = contacts_from_arrays(want)
    # The first chunk's frames are the sequential fit's, exactly (its frames win the overlap, and
    # its windows are the sequential fit's: chunk and overlap are multiples of the window).
    for j in range(4):
        for name in ("positions", "value", "face_id"):
            np.testing.assert_array_equal(getattr(gi[j]["right"], name), getattr(wi[j]["right"], name))
    # Every frame counted once: the map sums T frames, and the frames in contact never exceed T.
    assert ga["right"].frames_in_contact.max() <= 5
    diff = contact_difference(wi, wa, gi, ga)["right"]
    late = contact_difference(wi, wa, gi, ga, frames=[4])["right"]
    # Stated tolerance: the accumulated map within 10% (L1) of the sequential fit's, and the
    # contact faces of the cold-started chunk's own frame at F1 >= 0.8 against it (measured:
    # 0.9% and 0.95 on this capture; 2.3% / 0.96 and 12.8% / 0.71 on seeds 2 and 1).
    assert diff["accumulated_rel_l1"] < 0.10, diff
    assert late["face_f1"] >= 0.8, late


def test_cli_fits_a_bag_and_reports_a_bad_capture(cluster, captures, sequential, tmp_path, capsys):
    from dytact_nodes.bag.capture import capture_dir_to_bag

    bag = capture_dir_to_bag(captures["c0"], tmp_path / "bagged.mcap")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "capture.json").write_text("{}")
    out = tmp_path / "fits"
    assert main(["batch", str(bad), str(bag), "--out", str(out), "--max-retries", "0", "--quiet", *FIT_ARGS]) == 1
    err = capsys.readouterr().err
    assert "failed: bad" in err and "field 'format'" in err
    # The bag is converted on the worker and fitted: what `dytact bag to-capture` then `dytact fit` write
    # (not c0's fit: the bag carries the object cloud in float32), its summary naming the bag.
    assert main(["bag", "to-capture", str(bag), str(tmp_path / "bagged")]) == 0
    assert main(["fit", str(tmp_path / "bagged"), "--out", str(tmp_path / "ref"), *FIT_ARGS]) == 0
    got, want = load_contacts(out / "bagged" / "contacts.npz"), load_contacts(tmp_path / "ref" / "contacts.npz")
    assert all(np.array_equal(got[k], want[k]) for k in want)
    assert json.loads((out / "bagged" / "summary.json").read_text())["capture"] == str(bag)
    assert main(["batch", str(captures["c0"]), "--out", str(out), "--resources", "num_cpus=x"]) == 2
    assert "--resources' num_cpus='x' is not a number" in capsys.readouterr().err
    assert main(["batch", str(captures["c0"]), str(captures["c0"]), "--out", str(out)]) == 2
    assert "would both write" in capsys.readouterr().err


def _session_pids(sid: int) -> list[int]:
    res = subprocess.run(["ps", "-eo", "pid=,sid="], capture_output=True, text=True)
    return [int(p) for p, s in (line.split() for line in res.stdout.splitlines()) if int(s) == sid]


@pytest.mark.slow
def test_a_run_killed_midway_resumes_with_the_unfinished_captures(cluster, captures, sequential, tmp_path):
    out = tmp_path / "fits"
    srcs = [str(captures[n]) for n in NAMES]
    # One CPU: the captures run one after another, so the kill lands between them.
    proc = subprocess.Popen([sys.executable, "-m", "dytact_nodes.cli", "batch", *srcs, "--out", str(out),
                             "--num-cpus", "1", "--max-retries", "0", "--quiet", *FIT_ARGS],
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while not any((out / n / "summary.json").is_file() for n in NAMES):
            assert proc.poll() is None and time.monotonic() < deadline, "the batch ended before the kill"
            time.sleep(0.2)
    finally:
        # The driver and the local cluster it started (same session), by their ids.
        for pid in _session_pids(proc.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        proc.wait()
    for _ in range(50):
        if not _session_pids(proc.pid):
            break
        time.sleep(0.2)
    assert not _session_pids(proc.pid)
    before = {n for n in NAMES if (out / n / "summary.json").is_file()}
    assert 0 < len(before) < len(NAMES)
    report = fit_many(srcs, out, options=OPTIONS, max_retries=0, progress=False)
    assert set(report.skipped) == before and set(report.done) == set(NAMES) - before
    assert not [p for p in out.iterdir() if p.name.endswith(".partial")]
    for name in NAMES[:2]:
        _same_fit(out / name, sequential[name])


def _cmdline(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_a_killed_driver_leaves_no_ray_process_behind(captures, tmp_path):
    """kill -9 of the batch driver alone: every process of the local cluster it started goes with it,
    the agents too (Ray's DashboardAgent and RuntimeEnvAgent outlived it, orphaned, before the watchdog)."""
    from dytact_nodes import watchdog

    proc = subprocess.Popen([sys.executable, "-m", "dytact_nodes.cli", "batch", str(captures["c0"]), "--out",
                             str(tmp_path / "fits"), "--num-cpus", "1", "--quiet", *FIT_ARGS],
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    started: set = set()
    try:
        me = {(proc.pid, watchdog.process_table()[proc.pid][1])}
        deadline = time.monotonic() + 120
        while not any("ray::RuntimeEnvAgent" in _cmdline(p) for p, _ in started):
            assert proc.poll() is None and time.monotonic() < deadline, "the local cluster never came up"
            time.sleep(0.2)
            started = watchdog.refresh(me, watchdog.process_table()) - me
        assert any("ray::DashboardAgent" in _cmdline(p) for p, _ in started)
        # The watchdog looks every PERIOD_S: a process younger than that when the driver dies may
        # be missed (its documented gap; killing the instant the agent appears failed 1 run in 2).
        time.sleep(3 * watchdog.PERIOD_S)
        proc.kill()  # the driver only, by its id
        proc.wait(timeout=10)
        deadline = time.monotonic() + 20
        left = watchdog.alive(started, watchdog.process_table())
        while left and time.monotonic() < deadline:
            time.sleep(0.2)
            left = watchdog.alive(left, watchdog.process_table())
        assert not left, [_cmdline(p) for p, _ in left]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid, _ in watchdog.alive(started, watchdog.process_table()):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
