"""Batch fitting on Ray: many captures at once, and long captures in chunks.

    from dytact_nodes.batch import fit_many
    report = fit_many(["caps/a", "caps/b.mcap"], "fits", preset="tiny")   # local Ray cluster
    report = fit_many(["caps/long"], "fits", chunk=64, overlap=8, address="auto")
    print(report.failed)

Many captures: one Ray task per capture (a capture folder or a bag); each
writes exactly what ``dytact fit`` writes (contacts.npz, checkpoint.pt,
summary.json) into OUT/<name>/, by calling it. A bag is first turned into
a capture folder on the worker's local disk (``dytact bag to-capture``);
its summary names the bag.

Chunks (``chunk`` > 0): each capture is cut into chunks of `chunk` frames,
`overlap` shared with the next (:mod:`dytact_core.chunks`: the earlier
chunk wins the overlap); the driver reads the capture, puts each chunk's
frames into the object store once and hands the reference to one task per
chunk; the merged contacts go to OUT/<name>/contacts.npz (the same schema)
with a summary.json listing the chunks (no checkpoint: no single model
holds the whole sequence).

Finished, resumable: OUT/<name>/ is written in a hidden staging folder
beside it and renamed into place only when complete (atomic_output), so a
capture is finished exactly when OUT/<name>/summary.json exists. A rerun
skips finished captures (whose summary's config must match this run's),
removes the staging folders a killed run left and redoes the rest.

Failures: a task that raises is retried by Ray (`max_retries`, also when
its worker dies); an input error (a DytactError: bad capture, bad bag) is
not retried, since it would fail again. Each capture's fate is reported
(OUT/.batch/run-<time>.json) and one failure never stops the others.
Each capture's fitting output goes to OUT/.batch/logs/<name>.log.

Resources: `num_cpus` per task sets the fit's threads (numba's kernel
threads, and torch's where the preset leaves them unset: "threads" 0);
`num_gpus` > 0 puts the fit on "cuda" (Ray picks the GPU) unless a device
is given. Other keys are custom Ray resources.

Ray is imported only inside these functions (``pip install .[ray]``);
dytact_core never imports it.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from dytact_core.errors import CaptureError, ConfigError, DytactError
from dytact_core.jsonio import loads_json
from dytact_core.paths import inside

BATCH_DIR = ".batch"  # OUT/.batch: logs, run reports and the lock
FIT_OPTIONS = ("preset", "iterations", "window", "stride", "mano_dir", "device", "seed", "set")
_IGNORED_IN_RESUME = ("threads", "device")  # set per worker from its resources


# -- options -------------------------------------------------------------------------
@dataclass(frozen=True)
class Resources:
    """What one task asks of the cluster (Ray's num_cpus, num_gpus and custom resources)."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0
    custom: dict[str, float] = field(default_factory=dict)

    @property
    def threads(self) -> int:
        """Threads a task may run: its CPUs, at least one."""
        return max(1, int(self.num_cpus))

    def ray_options(self) -> dict[str, Any]:
        out: dict[str, Any] = {"num_cpus": self.num_cpus, "num_gpus": self.num_gpus}
        if self.custom:
            out["resources"] = dict(self.custom)
        return out


def parse_resources(items: Sequence[str] | Mapping[str, float] | None) -> Resources:
    """["num_cpus=2", "num_gpus=1", "bigmem=1"] (or a mapping) -> Resources."""
    if items is None:
        return Resources()
    pairs: dict[str, str | float] = {}
    if isinstance(items, Mapping):
        pairs = dict(items)
    else:
        for item in items:
            for part in str(item).split(","):
                key, sep, value = part.partition("=")
                if not sep or not key.strip():
                    raise ConfigError(f"batch: field '--resources' expects KEY=VALUE, got {part!r}")
                pairs[key.strip()] = value.strip()
    values: dict[str, float] = {}
    for key, value in pairs.items():
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"batch: field '--resources' {key}={value!r} is not a number") from None
        if not number >= 0 or number == float("inf"):
            raise ConfigError(f"batch: field '--resources' {key}={value!r} must be finite and >= 0")
        values[key] = number
    num_cpus = values.pop("num_cpus", 1.0)
    num_gpus = values.pop("num_gpus", 0.0)
    if num_cpus == 0 and num_gpus == 0:
        raise ConfigError("batch: field '--resources' gives a task neither CPUs nor GPUs (num_cpus=0, num_gpus=0)")
    return Resources(num_cpus, num_gpus, values)


def fit_options(preset: str = "cpu", overrides: Mapping[str, Any] | None = None, *, iterations: int | None = None,
                window: int | None = None, stride: int | None = None, mano_dir: str | None = None,
                device: str | None = None, seed: int | None = None) -> dict[str, Any]:
    """The options ``dytact fit`` takes, as a dict (the `set` list holds KEY=VALUE overrides)."""
    def text(value: Any) -> str:
        if isinstance(value, bool):
            return "true" if value else "false"
        if isinstance(value, (tuple, list)):
            return ",".join(text(v) for v in value)
        return str(value)

    return {"preset": preset, "iterations": iterations, "window": window, "stride": stride,
            "mano_dir": None if mano_dir is None else str(mano_dir), "device": device, "seed": seed,
            "set": [f"{k}={text(v)}" for k, v in (overrides or {}).items()]}


def _fit_namespace(options: Mapping[str, Any], **extra: Any) -> argparse.Namespace:
    missing = [k for k in FIT_OPTIONS if k not in options]
    if missing:
        raise ConfigError(f"batch: fit options lack field(s) {missing}")
    return argparse.Namespace(**{k: options[k] for k in FIT_OPTIONS}, **extra)


def task_config(options: Mapping[str, Any], resources: Resources) -> tuple[dict[str, Any], Any]:
    """The fit options and FitConfig one task runs with, its threads and device set from `resources`
    (numba's kernel threads are set here too)."""
    from dytact_core.fit.cli import config_from_args

    options = dict(options, set=list(options["set"]))
    if options["device"] is None and resources.num_gpus > 0:
        options["device"] = "cuda"
    config = config_from_args(_fit_namespace(options))
    if config.threads == 0:
        options["set"].append(f"threads={resources.threads}")
        config = config.override(threads=resources.threads)
    try:
        import numba

        numba.set_num_threads(min(resources.threads, numba.config.NUMBA_NUM_THREADS))
    except ImportError:  # pragma: no cover - numba is a dependency
        pass
    return options, config


def driver_config(options: Mapping[str, Any]):
    """The FitConfig of `options` as the driver sees it (device left at cpu: the driver may have no GPU),
    so that a bad option fails before any task starts."""
    from dytact_core.fit.cli import config_from_args

    return config_from_args(_fit_namespace(dict(options, device=None)))


# -- sources and outputs -------------------------------------------------------------
def source_kind(path: Path) -> str:
    """"capture" (a folder with capture.json) or "bag" (a .mcap file, or a rosbag2 folder with metadata.yaml)."""
    if path.is_dir() and (path / "capture.json").is_file():
        return "capture"
    if (path.is_file() and path.suffix == ".mcap") or (path.is_dir() and (path / "metadata.yaml").is_file()):
        return "bag"
    if not path.exists():
        raise CaptureError(f"{path}: source does not exist")
    raise CaptureError(f"{path}: not a capture folder (no capture.json) nor a bag (.mcap file, or a folder "
                       "with metadata.yaml)")


def source_name(path: Path) -> str:
    """The output folder name of a source: the folder's name, or the .mcap file's stem."""
    path = Path(os.path.abspath(path))
    return path.stem if path.is_file() and path.suffix == ".mcap" else path.name


def _staging_pattern(name: str) -> re.Pattern:
    # What atomic_output leaves beside OUT/<name> when its process is killed.
    return re.compile(rf"^\.{re.escape(name)}\.[A-Za-z0-9_]+\.partial$")


def remove_stale_staging(out: Path, name: str) -> list[Path]:
    """Remove the staging folders a killed run left for OUT/<name>; returns them."""
    pattern = _staging_pattern(name)
    gone = [p for p in out.iterdir() if pattern.match(p.name)] if out.is_dir() else []
    for p in gone:
        shutil.rmtree(p, ignore_errors=True)
    return gone


def finished(target: Path, config: Mapping[str, Any] | None = None, chunking: tuple[int, int] | None = None) -> bool:
    """Whether OUT/<name> is a finished output: it holds summary.json (written last, and the folder
    appears only whole). With `config`, the summary's config must match it (threads and device aside),
    and its chunking (chunk, overlap; None for a whole fit) must be `chunking`."""
    summary = target / "summary.json"
    if not summary.is_file():
        return False
    if config is None:
        return True
    recorded = loads_json(summary.read_bytes(), str(summary), ConfigError,
                          hint="; remove the folder or pass --overwrite")
    if not isinstance(recorded, dict):
        raise ConfigError(f"{summary}: expected a JSON object; remove the folder or pass --overwrite")
    was = recorded.get("config") if isinstance(recorded.get("config"), dict) else {}
    want = json.loads(json.dumps(config))  # tuples as lists, as the summary holds them
    differ = sorted(k for k in set(was) | set(want) if k not in _IGNORED_IN_RESUME and was.get(k) != want.get(k))
    if differ:
        raise ConfigError(f"{summary}: field 'config' differs from this run's ({', '.join(differ[:5])}); "
                          "this capture was fitted with other settings: pass --overwrite to redo it, or another --out")
    chunked = recorded.get("chunked")
    recorded_chunking = None if not chunked else (chunked.get("chunk"), chunked.get("overlap"))
    if recorded_chunking != (None if chunking is None else tuple(chunking)):
        def said(ch):
            return "a whole fit" if ch is None else f"chunk {ch[0]}, overlap {ch[1]}"

        raise ConfigError(f"{summary}: field 'chunked' says {said(recorded_chunking)}, this run asks for "
                          f"{said(chunking)}: pass --overwrite to redo it, or another --out")
    return True


# -- what a task runs ----------------------------------------------------------------
@contextlib.contextmanager
def _logged(out: Path, name: str, header: str):
    log = out / BATCH_DIR / "logs" / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a", buffering=1) as fh, contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
        print(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} pid {os.getpid()}: {header}", flush=True)
        yield


def fit_to_folder(source: Path, target: Path, options: Mapping[str, Any], overwrite: bool = False) -> None:
    """What ``dytact fit SOURCE --out TARGET`` writes, for a capture folder or a bag (converted first)."""
    from dytact_core.fit import cli as fit_cli
    from dytact_core.paths import atomic_output

    source = Path(source)
    kind = source_kind(source)
    with atomic_output(target, overwrite, inputs=[source]) as staged:
        if kind == "capture":
            fit_cli.run(_fit_namespace(options, capture=source, out=staged, overwrite=False))
            return
        from dytact_nodes.bag.capture import bag_to_capture_dir

        with tempfile.TemporaryDirectory(prefix="dytact-batch-") as tmp:
            capture_dir = Path(tmp) / target.name
            bag_to_capture_dir(source, capture_dir)
            fit_cli.run(_fit_namespace(options, capture=capture_dir, out=staged, overwrite=False))
        summary = json.loads((staged / "summary.json").read_text())
        summary["capture"] = str(source)
        (staged / "summary.json").write_text(json.dumps(summary, indent=1))


def run_capture(source: str, out: str, name: str, options: dict, resources: Resources, overwrite: bool) -> dict:
    """One capture's task: fit it into OUT/<name>/. An input error is returned (not retried); anything
    else raises, and Ray retries it."""
    t0 = time.perf_counter()
    with _logged(Path(out), name, f"fit {source} -> {Path(out) / name}"):
        try:
            options, _ = task_config(options, resources)
            fit_to_folder(Path(source), Path(out) / name, options, overwrite)
        except DytactError as exc:
            print(f"error: {exc}", flush=True)
            return {"ok": False, "error": str(exc)}
    return {"ok": True, "seconds": time.perf_counter() - t0}


def _tracked(runner: Callable[..., Any], tracker: Any, key: str, *args: Any) -> Any:
    """Run `runner(*args)`, telling `tracker` when it starts and ends (attempts, what runs now)."""
    tracker.start.remote(key)
    try:
        return runner(*args)
    finally:
        tracker.end.remote(key)


def run_chunk(capture: Any, chunk: Any, out: str, name: str, options: dict, resources: Resources) -> Any:
    """One chunk's task: fit its frames (`capture`, from the object store) and return a ChunkResult,
    or {"ok": False, "error": ...} on an input error."""
    from dytact_core.chunks import chunk_config, fit_chunk

    with _logged(Path(out), f"{name}.chunk{chunk.index}", f"chunk {chunk.index} of {name}: "
                 f"frames {chunk.start}-{chunk.stop - 1}"):
        try:
            _, config = task_config(options, resources)
            return fit_chunk(capture, chunk, chunk_config(config, [chunk]), progress=True)
        except DytactError as exc:
            print(f"error: {exc}", flush=True)
            return {"ok": False, "error": str(exc)}


class _Tracker:
    """A Ray actor the tasks tell when they start and end: attempts, what runs now and for how long,
    and how long finished attempts took (all on the actor's clock)."""

    def __init__(self) -> None:
        self.attempts: dict[str, int] = {}
        self.running: dict[str, float] = {}
        self.durations: list[float] = []

    def start(self, key: str) -> None:
        self.attempts[key] = self.attempts.get(key, 0) + 1
        self.running[key] = time.time()

    def end(self, key: str) -> None:
        started = self.running.pop(key, None)
        if started is not None:
            self.durations.append(time.time() - started)

    def snapshot(self) -> tuple[dict[str, int], dict[str, float], list[float]]:
        now = time.time()
        return dict(self.attempts), {k: now - t for k, t in self.running.items()}, list(self.durations)


# -- the report ----------------------------------------------------------------------
@dataclass
class CaptureStatus:
    """One capture's fate in a batch: status "done", "skipped" (finished before) or "failed"."""

    name: str
    source: str
    status: str = "queued"
    attempts: int = 0
    seconds: float = 0.0
    error: str | None = None
    chunks: int = 0


@dataclass
class BatchReport:
    out: Path
    captures: list[CaptureStatus]
    seconds: float = 0.0
    report_path: Path | None = None

    def named(self, status: str) -> list[str]:
        return [c.name for c in self.captures if c.status == status]

    @property
    def done(self) -> list[str]:
        return self.named("done")

    @property
    def skipped(self) -> list[str]:
        return self.named("skipped")

    @property
    def failed(self) -> list[str]:
        return self.named("failed")

    def to_dict(self) -> dict:
        return {"out": str(self.out), "seconds": self.seconds, "captures": [asdict(c) for c in self.captures]}


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}h{rest // 60:02d}m{rest % 60:02d}s" if h else f"{rest // 60}m{rest % 60:02d}s"


def eta_seconds(queued: int, running: Sequence[float], durations: Sequence[float]) -> float | None:
    """Seconds until every task has run: the work left (each running task's mean duration less what it
    has run, each queued task's mean duration) over the tasks running at once; None before any finished."""
    if not durations:
        return None
    mean = sum(durations) / len(durations)
    work = sum(max(mean - ran, 0.0) for ran in running) + queued * mean
    return work / max(len(running), 1)


class _Progress:
    """One line per change (and every `every` seconds): done, running, failed, queued, ETA."""

    def __init__(self, total: int, enabled: bool, every: float = 30.0) -> None:
        self.total, self.enabled, self.every = total, enabled, every
        self.t0 = time.perf_counter()
        self.last: tuple | None = None
        self.last_time = 0.0

    def show(self, done: int, failed: int, running: Sequence[float] = (), durations: Sequence[float] = (),
             note: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        state = (done, failed, len(running), note)
        if state == self.last and now - self.last_time < self.every:
            return
        self.last, self.last_time = state, now
        left = self.total - done - failed
        queued = max(0, left - len(running))
        eta = 0.0 if not left else eta_seconds(queued, running, durations)
        line = (f"batch: {done}/{self.total} done, {len(running)} running, {failed} failed, {queued} queued; "
                f"elapsed {_clock(now - self.t0)}, ETA {'unknown' if eta is None else _clock(eta)}")
        print(line + (f"  ({note})" if note else ""), file=sys.stderr, flush=True)


# -- the driver ----------------------------------------------------------------------
def fit_many(
    sources: Sequence[str | Path],
    out: str | Path,
    *,
    preset: str = "cpu",
    overrides: Mapping[str, Any] | None = None,
    options: Mapping[str, Any] | None = None,
    chunk: int = 0,
    overlap: int = 0,
    address: str | None = None,
    num_cpus: int | None = None,
    resources: Sequence[str] | Mapping[str, float] | Resources | None = None,
    max_retries: int = 2,
    overwrite: bool = False,
    progress: bool = True,
    runner: Callable[..., dict] | None = None,
) -> BatchReport:
    """Fit every source (capture folder or bag) into OUT/<name>/ on a Ray cluster.

    Parameters
    ----------
    sources : capture folders and bags; their names (folder name, .mcap stem) must differ
    out : the output folder (created); OUT/<name>/ per capture, OUT/.batch/ for logs and reports
    preset, overrides : the fit's configuration, as ``dytact fit --preset P --set K=V``;
        or `options`, a dict from :func:`fit_options` (takes precedence)
    chunk, overlap : fit each capture in chunks of `chunk` frames sharing `overlap` (0: whole captures)
    address : a running Ray cluster to join ("auto", "HOST:PORT", "ray://HOST:10001");
        None starts a local one (with `num_cpus` CPUs, default all). A Ray already
        initialised in this process is used as it is, and left running.
    resources : per task: Resources, or "num_cpus=1" style items / a mapping (see :func:`parse_resources`)
    max_retries : retries of a task that raises or whose worker dies (input errors are not retried)
    overwrite : redo finished captures too (each replaced atomically)
    progress : print a progress line to stderr on every change, and a summary at the end
        (failed captures are listed on stderr either way)
    runner : replaces :func:`run_capture` (same arguments), e.g. to inject failures in tests

    Returns
    -------
    BatchReport; it is also written to OUT/.batch/run-<UTC time>.json.
    """
    t0 = time.perf_counter()
    if not sources:
        raise ConfigError("batch: no sources given")
    if max_retries < 0:
        raise ConfigError(f"batch: field '--max-retries' must be >= 0, got {max_retries}")
    if chunk < 0:
        raise ConfigError(f"batch: field '--chunk' must be >= 0, got {chunk}")
    if chunk and not 0 <= overlap < chunk:
        raise ConfigError(f"batch: field '--overlap' must be in [0, --chunk={chunk}), got {overlap}")
    if not chunk and overlap:
        raise ConfigError(f"batch: field '--overlap' is {overlap}, but it needs --chunk")
    res = resources if isinstance(resources, Resources) else parse_resources(resources)
    opts = dict(options) if options is not None else fit_options(preset, overrides)
    if opts.get("device") not in (None, "cpu") and res.num_gpus == 0 and str(opts["device"]).startswith("cuda"):
        raise ConfigError(f"batch: field '--device' is {opts['device']!r}, but the tasks ask for no GPU: "
                          "add --resources num_gpus=1 (Ray hides the GPUs from a task that asks for none)")
    config = driver_config(opts)
    out = Path(os.path.abspath(out))
    if out.exists() and not out.is_dir():
        raise ConfigError(f"batch: field '--out' is {str(out)!r}, which exists and is not a folder")
    statuses = _plan(sources, out)
    for c in statuses:
        if inside(out, c.source):
            raise ConfigError(f"batch: field '--out' is {str(out)!r}, which is the source {c.source!r} or lies "
                              "inside it: OUT/<name>/ and OUT/.batch/ would be written into the input; choose "
                              "another --out")
    out.mkdir(parents=True, exist_ok=True)
    (out / BATCH_DIR).mkdir(exist_ok=True)
    report = BatchReport(out, statuses)
    with _lock(out):
        todo = _triage(report, out, config, overwrite, chunk, overlap)
        try:
            if todo:
                _run(report, todo, out, opts, config, res, chunk, overlap, address, num_cpus, max_retries,
                     overwrite, progress, runner or run_capture)
        finally:
            report.seconds = time.perf_counter() - t0
            report.report_path = _write_report(report, out)
    if progress:
        print(f"batch: {len(report.done)} done, {len(report.skipped)} skipped (finished before), "
              f"{len(report.failed)} failed in {_clock(report.seconds)}; report {report.report_path}",
              file=sys.stderr, flush=True)
    for c in report.captures:  # failures are always told, progress or not
        if c.status == "failed":
            print(f"  failed: {c.name} ({c.source}) after {c.attempts} attempt(s): {c.error}",
                  file=sys.stderr, flush=True)
    return report


def _plan(sources: Sequence[str | Path], out: Path) -> list[CaptureStatus]:
    from dytact_core.paths import check_component

    seen: dict[str, str] = {}
    statuses = []
    for src in sources:
        path = Path(src)
        source_kind(path)  # refuse what is neither a capture nor a bag before anything runs
        name = source_name(path)
        check_component(name, str(path), "name", ConfigError)
        if name.startswith("."):
            raise ConfigError(f"{path}: field 'name' is {name!r}; names starting with '.' are reserved "
                              "(OUT/.batch, staging folders)")
        if name in seen:
            raise ConfigError(f"batch: sources {seen[name]!r} and {str(path)!r} would both write {out / name}; "
                              "rename one")
        seen[name] = str(path)
        # Absolute: a worker may start in another folder (or on another node, the same shared path).
        statuses.append(CaptureStatus(name=name, source=os.path.abspath(path)))
    return statuses


def _triage(report: BatchReport, out: Path, config: Any, overwrite: bool, chunk: int,
            overlap: int) -> list[CaptureStatus]:
    """Mark finished captures skipped (or failed, when finished with other settings); return the rest."""
    todo = []
    for c in report.captures:
        target = out / c.name
        try:
            if not overwrite and finished(target, config.to_dict(), (chunk, overlap) if chunk else None):
                c.status = "skipped"
                continue
            if not overwrite and (target.exists() or target.is_symlink()):
                if not (target.is_dir() and not any(target.iterdir())):
                    raise ConfigError(f"{target}: exists and is not a finished output (no summary.json); "
                                      "remove it or pass --overwrite")
        except ConfigError as exc:
            c.status, c.error = "failed", str(exc)
            continue
        remove_stale_staging(out, c.name)
        todo.append(c)
    return todo


@contextlib.contextmanager
def _lock(out: Path):
    """One batch run per output folder at a time (they would remove each other's staging folders)."""
    import fcntl

    path = out / BATCH_DIR / "lock"
    with open(path, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ConfigError(f"{path}: another batch run is writing to {out}; wait for it or choose another "
                              "--out") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _write_report(report: BatchReport, out: Path) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    path = out / BATCH_DIR / f"run-{stamp}-{os.getpid()}.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report.to_dict(), indent=1))
    os.replace(tmp, path)
    return path


def _connect(address: str | None, num_cpus: int | None) -> Callable[[], None] | None:
    """Join or start Ray; returns what stops it when this call started it (None: it was running already).

    A local cluster gets a watchdog (:mod:`dytact_nodes.watchdog`): should
    the driver die without stopping it (``kill -9``), the watchdog stops the
    cluster's processes, which Ray's agents would otherwise outlive."""
    try:
        import ray
    except ImportError:
        raise ConfigError("batch: Ray is not installed; install the extra: pip install 'dytact[ray]'") from None
    if ray.is_initialized():
        return None
    kwargs: dict[str, Any] = {"include_dashboard": False, "logging_level": "warning"}
    if address is None:
        if num_cpus is not None:
            if num_cpus < 1:
                raise ConfigError(f"batch: field '--num-cpus' must be >= 1, got {num_cpus}")
            kwargs["num_cpus"] = num_cpus
    else:
        kwargs["address"] = address
    from . import watchdog

    guard = watchdog.start() if address is None else None  # it follows what ray.init starts

    def stop() -> None:
        ray.shutdown()
        if guard is not None:  # it stops what ray.shutdown left, and exits
            guard.close()

    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        if guard is not None:
            guard.close()
        where = f"the Ray cluster at {address!r}" if address else "a local Ray cluster"
        raise ConfigError(f"batch: cannot start or join {where} ({exc})") from None
    if guard is not None:
        guard.follow()  # the cluster's processes, known to the watchdog even if this one dies now
    return stop


def _error_text(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None) or exc
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[-1] if text else ''}"


def _run(report: BatchReport, todo: list[CaptureStatus], out: Path, opts: dict, config: Any, res: Resources,
         chunk: int, overlap: int, address: str | None, num_cpus: int | None, max_retries: int,
         overwrite: bool, progress: bool, runner: Callable[..., dict]) -> None:
    stop_cluster = _connect(address, num_cpus)
    import ray

    try:
        tracker = ray.remote(num_cpus=0)(_Tracker).remote()
        task_opts = dict(res.ray_options(), max_retries=max_retries, retry_exceptions=True)
        pending: dict[Any, tuple[CaptureStatus, Any]] = {}  # ref -> (capture, chunk or None)
        chunk_parts: dict[str, dict[int, Any]] = {}
        chunk_plans: dict[str, list] = {}
        t_start: dict[str, float] = {}
        units = 0
        remote = ray.remote(_tracked).options(**task_opts)
        bar = _Progress(0, progress)
        for c in todo:
            c.status = "queued"
            t_start[c.name] = time.perf_counter()
            if not chunk:
                ref = remote.remote(runner, tracker, c.name, c.source, str(out), c.name, opts, res, overwrite)
                pending[ref] = (c, None)
                units += 1
                continue
            try:
                plan, refs, stamps = _submit_chunks(c, out, opts, config, res, chunk, overlap, remote, tracker, ray)
            except DytactError as exc:
                c.status, c.error = "failed", str(exc)
                continue
            chunk_plans[c.name], chunk_parts[c.name] = (plan, stamps), {}
            c.chunks = len(plan)
            for part, ref in zip(plan, refs):
                pending[ref] = (c, part)
            units += len(plan)
            bar.total = units
            bar.show(0, 0, note=f"submitted {c.name}: {len(plan)} chunks")
        bar.total = units
        done_units = failed_units = 0
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                c, part = pending.pop(ref)
                try:
                    result = ray.get(ref)
                    error = result.get("error") if isinstance(result, dict) and not result.get("ok") else None
                except Exception as exc:  # the task's last attempt raised, or its worker died
                    result, error = None, _error_text(exc)
                if error is not None:
                    failed_units += 1
                    if c.status != "failed":
                        c.status, c.error = "failed", error if part is None else f"chunk {part.index}: {error}"
                        _cancel_rest(c, pending, ray)
                    continue
                done_units += 1
                if part is None:
                    c.status = "done"
                    c.seconds = time.perf_counter() - t_start[c.name]
                elif c.status != "failed":
                    chunk_parts[c.name][part.index] = result
                    if len(chunk_parts[c.name]) == len(chunk_plans[c.name][0]):
                        try:
                            _write_chunked(c, out, config, chunk, overlap, chunk_plans[c.name],
                                           chunk_parts.pop(c.name), overwrite)
                            c.status = "done"
                        except DytactError as exc:
                            c.status, c.error = "failed", str(exc)
                        c.seconds = time.perf_counter() - t_start[c.name]
            attempts, running, durations = _snapshot(tracker, ray)
            for c in todo:
                keys = [k for k in attempts if k == c.name or k.startswith(c.name + "#")]
                if keys:
                    c.attempts = max(attempts[k] for k in keys)
            live = {c.name for c, _ in pending.values()}
            bar.show(done_units, failed_units, [t for k, t in running.items() if k.split("#")[0] in live], durations)
        bar.show(done_units, failed_units)
    except KeyboardInterrupt:
        for c in todo:
            if c.status == "queued":
                c.status, c.error = "failed", "interrupted"
        _cancel_all(pending, ray)
        raise
    finally:
        if stop_cluster is not None:
            stop_cluster()


def _snapshot(tracker: Any, ray: Any) -> tuple[dict[str, int], dict[str, float], list[float]]:
    try:
        return ray.get(tracker.snapshot.remote(), timeout=5.0)
    except Exception:  # progress only: never let it stop the batch
        return {}, {}, []


def _cancel_rest(c: CaptureStatus, pending: dict, ray: Any) -> None:
    """A chunk failed for good: its capture cannot be merged, so its other chunks stop."""
    for ref, (other, _) in list(pending.items()):
        if other is c:
            ray.cancel(ref, force=True)
            del pending[ref]


def _cancel_all(pending: dict, ray: Any) -> None:
    for ref in list(pending):
        with contextlib.suppress(Exception):
            ray.cancel(ref, force=True)


def _load_source(c: CaptureStatus):
    from dytact_core.capture import load_capture

    path = Path(c.source)
    if source_kind(path) == "capture":
        return load_capture(path, load_gt=False)
    from dytact_nodes.bag.capture import read_capture
    from dytact_nodes.bag.mcap import BagReader

    with BagReader(path) as reader:
        capture = read_capture(reader).capture
    capture.validate()
    return capture


def _submit_chunks(c: CaptureStatus, out: Path, opts: dict, config: Any, res: Resources, chunk: int, overlap: int,
                   remote: Any, tracker: Any, ray: Any) -> tuple[list, list, Any]:
    """Read one capture, put each chunk's frames into the object store once, start one task per chunk."""
    from dytact_core.chunks import chunk_capture, chunk_config, chunk_start_object_points, plan_chunks

    capture = _load_source(c)
    plan = plan_chunks(capture.num_frames, chunk, overlap)
    starts = chunk_start_object_points(capture, chunk_config(config, plan), [p.start for p in plan])
    refs = []
    for part in plan:
        data = ray.put(chunk_capture(capture, part, starts[part.start]))
        key = f"{c.name}#{part.index}"
        refs.append(remote.remote(run_chunk, tracker, key, data, part, str(out), c.name, opts, res))
    return plan, refs, capture.stamps_ns


def _write_chunked(c: CaptureStatus, out: Path, config: Any, chunk: int, overlap: int, planned: tuple,
                   parts: dict[int, Any], overwrite: bool) -> None:
    from dytact_core.chunks import chunk_config, merge_chunks
    from dytact_core.export import contacts_to_arrays, save_contacts
    from dytact_core.paths import atomic_output

    plan, stamps = planned
    ordered = [parts[p.index] for p in plan]
    merged = merge_chunks(ordered, stamps)
    cfg = chunk_config(config, plan)
    with atomic_output(out / c.name, overwrite, inputs=[c.source]) as staged:
        staged.mkdir()
        save_contacts(staged / "contacts.npz",
                      contacts_to_arrays(merged.instant, merged.accumulated, merged.stamps_ns, cfg.tau, config=cfg))
        counts = [{side: len(x) for side, x in frame.items()} for frame in merged.instant]
        summary = {
            "capture": c.source, "frames": len(stamps), "config": config.to_dict(),
            "chunked": {"chunk": chunk, "overlap": overlap, "window": cfg.window,
                        "rule": "overlap frames come from the earlier chunk; the accumulated map sums the "
                                "owned frames in order",
                        "chunks": [{"index": p.index, "start": p.start, "stop": p.stop, "own_start": p.own_start,
                                    "seconds": parts[p.index].seconds, "surfels": parts[p.index].surfels,
                                    "windows": parts[p.index].windows} for p in plan]},
            "fit_seconds": sum(parts[p.index].seconds for p in plan),
            "fit_seconds_per_frame": sum(parts[p.index].seconds for p in plan) / len(stamps),
            "contact_points_per_frame": counts,
        }
        (staged / "summary.json").write_text(json.dumps(summary, indent=1))
