"""Checkpoints: a fit's whole state written to one file and read back, every
field checked, so a fit resumes exactly where it stopped; the file holds
only tensors and plain values, read with torch's restricted unpickler."""
from __future__ import annotations

import io
import math
import pickle
import random
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dytact_core.capture import Capture
from dytact_core.errors import ConfigError, FitError
from dytact_core.fit.config import FitConfig
from dytact_core.fit.model import DyTactModel
from dytact_core.fit.state import FitState, build_optimizers, init_state

# 2: numpy's RNG state is stored as a tensor, so checkpoints load with weights_only.
# 3: the per-camera colour gains (FitConfig.camera_gains).
CHECKPOINT_VERSION = 3


def save_checkpoint(state: FitState, path: str | Path) -> Path:
    """Write everything needed to resume: parameters, optimiser and strategy
    state, RNG states, the configuration and the counters. Written to a
    temporary file first, so an interrupted save never leaves a torn file.

    The payload holds only tensors and plain Python values (dicts, lists,
    tuples, numbers, strings), so :func:`load_checkpoint` can read it with
    torch's restricted unpickler.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "version": CHECKPOINT_VERSION,
        "config": state.config.to_dict(),
        "model": state.model.state_dict(),
        "optimizers": {g: {k: o.state_dict() for k, o in opts.items()} for g, opts in state.optimizers.items()},
        "strategy_states": state.strategy_states,
        "generator": state.generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": _numpy_rng_to_plain(np.random.get_state()),
        "python_rng": random.getstate(),
        "counters": {"step": state.step, "window": state.window, "window_step": state.window_step,
                     "window_start": state.model.window_start,
                     "fitted_until": state.fitted_until, "fit_seconds": state.fit_seconds},
        "history": state.history,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    # Serialised in memory, written by Python: a full disk is an OSError naming the file, not torch's
    # RuntimeError from inside its zip writer.
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    tmp.write_bytes(buffer.getbuffer())
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path, capture: Capture) -> FitState:
    """Rebuild a :class:`FitState` saved by :func:`save_checkpoint` for `capture`."""
    path = Path(path)
    if not path.is_file():
        raise FitError(f"{path}: checkpoint does not exist")
    try:
        with warnings.catch_warnings():
            # torch warns about the pickle protocol of files it did not write; the
            # refusal below already says what is wrong with such a file.
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            # weights_only: a checkpoint may come from anywhere, and a full
            # unpickler runs whatever callable the file names.
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        refused = _refused_global(exc)
        if refused is None:
            raise FitError(f"{path}: not a readable checkpoint (UnpicklingError: {exc})") from None
        raise FitError(f"{path}: refused: the checkpoint holds something other than tensors and plain values "
                       f"({refused}); loading it could run code") from None
    except Exception as exc:  # torch raises many types for a corrupt file
        raise FitError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("version") != CHECKPOINT_VERSION:
        raise FitError(f"{path}: field 'version' is {payload.get('version') if isinstance(payload, dict) else None!r}, "
                       f"expected {CHECKPOINT_VERSION}")
    missing = [k for k in _CHECKPOINT_FIELDS if k not in payload]
    if missing:
        raise FitError(f"{path}: checkpoint lacks field(s) {missing}")
    try:
        config = FitConfig.from_dict(payload["config"])
    except ConfigError as exc:
        raise FitError(f"{path}: field 'config': {exc}") from None
    sd = payload["model"]
    if not isinstance(sd, dict):
        raise FitError(f"{path}: field 'model' is {type(sd).__name__}, expected a mapping of tensors")
    quats = sd.get(_FRAMES_FIELD)
    if not torch.is_tensor(quats) or quats.ndim != 2 or quats.shape[0] < 1:
        raise FitError(f"{path}: field 'model.{_FRAMES_FIELD}' is {_described(quats)}, expected a (T >= 1, 4) tensor")
    saved_frames = int(quats.shape[0])
    if saved_frames > capture.num_frames:
        raise FitError(f"{path}: checkpoint covers {saved_frames} frames, the capture only {capture.num_frames}")
    # A streamed fit may have seen fewer frames than the capture now holds.
    state = init_state(capture.subset(frames=range(saved_frames)) if saved_frames < capture.num_frames
                       else capture, config)
    counts = _check_model_state(sd, state.model, path)
    # Density control changed the surfel counts: resize before loading.
    for name, params in state.model.group_params().items():
        prefix = _param_prefix(state.model, name)
        for key in list(params.keys()):
            saved = sd[f"{prefix}.{key}"]
            params[key] = torch.nn.Parameter(saved.clone(), requires_grad=params[key].requires_grad)
    try:
        state.model.load_state_dict(sd)
    except RuntimeError as exc:
        raise FitError(f"{path}: checkpoint does not match the capture ({exc})") from None
    state.optimizers = build_optimizers(state.model, config)
    _load_optimizers(state.optimizers, payload["optimizers"], path)
    state.strategy_states = _checked_strategy_states(payload["strategy_states"], state.strategy_states, counts, path)
    for name, restore in (("generator", state.generator.set_state), ("torch_rng", torch.set_rng_state),
                          ("numpy_rng", lambda v: np.random.set_state(_numpy_rng_from_plain(v))),
                          ("python_rng", random.setstate)):
        try:
            restore(payload[name])
        except (TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise FitError(f"{path}: field {name!r} is not a random generator state ({type(exc).__name__}: "
                           f"{str(exc)[:120]})") from None
    c = _checked_counters(payload["counters"], saved_frames, path)
    if not isinstance(payload["history"], list):
        raise FitError(f"{path}: field 'history' is {type(payload['history']).__name__}, expected a list")
    state.step, state.window_step, state.fitted_until = c["step"], c["window_step"], c["fitted_until"]
    state.model.window_start = c["window_start"]
    state.window = tuple(c["window"]) if c["window"] is not None else None
    state.fit_seconds = c["fit_seconds"]
    state.history = payload["history"]
    return state


_CHECKPOINT_FIELDS = ("config", "model", "optimizers", "strategy_states", "generator", "torch_rng",
                      "numpy_rng", "python_rng", "counters", "history")
_FRAMES_FIELD = "objects.0.pose_quats"  # (T, 4): the frames the checkpoint covers


def _described(value: Any) -> str:
    """A short description of a checkpoint value for a message: a tensor's shape and dtype, else its type."""
    if torch.is_tensor(value):
        return f"a {tuple(value.shape)} {str(value.dtype).removeprefix('torch.')} tensor"
    return "missing" if value is None else f"a {type(value).__name__}"


def _check_finite(value: Tensor, field: str, path: Path) -> None:
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        bad = int((~torch.isfinite(value)).sum())
        raise FitError(f"{path}: field {field!r} has {bad} non-finite value(s) (NaN or inf)")


def _check_model_state(sd: dict, model: DyTactModel, path: Path) -> dict[str, int]:
    """Check the checkpoint's model tensors against a model built for the capture; returns the surfel
    count of each group.

    Every tensor of the model must be there (and nothing else), with the model's dtype and shape, and
    finite. A group's surfel attributes may hold another count than a fresh model's (density control
    changed it), but one count for the whole group; face ids must name faces of the hand mesh.
    """
    reference = model.state_dict()
    missing, unknown = sorted(set(reference) - set(sd)), sorted(set(sd) - set(reference))
    if missing or unknown:
        raise FitError(f"{path}: field 'model' does not match the capture's model: "
                       + "; ".join(f"{what} {keys[:4]}{' ...' if len(keys) > 4 else ''}"
                                   for what, keys in (("lacks", missing), ("has unknown", unknown)) if keys))
    groups = {_param_prefix(model, g): g for g in model.group_params()}
    counts: dict[str, tuple[int, str]] = {}
    for key, ref in reference.items():
        value, field = sd[key], f"model.{key}"
        if not torch.is_tensor(value) or value.dtype != ref.dtype:
            raise FitError(f"{path}: field {field!r} is {_described(value)}, expected a "
                           f"{str(ref.dtype).removeprefix('torch.')} tensor")
        prefix = key.rpartition(".")[0]
        if prefix in groups:
            if value.shape[1:] != ref.shape[1:] or value.ndim != ref.ndim:
                raise FitError(f"{path}: field {field!r} has shape {tuple(value.shape)}, expected (N, "
                               f"{', '.join(str(n) for n in ref.shape[1:])}) surfels")
            n, first = counts.setdefault(groups[prefix], (int(value.shape[0]), key))
            if value.shape[0] != n:
                raise FitError(f"{path}: field {field!r} has {value.shape[0]} surfels, field 'model.{first}' "
                               f"{n}: the surfel counts of group {groups[prefix]!r} disagree")
        elif value.shape != ref.shape:
            raise FitError(f"{path}: field {field!r} has shape {tuple(value.shape)}, expected {tuple(ref.shape)}")
        _check_finite(value, field, path)
        if key.endswith(".params.face_ids") and value.numel():
            faces = reference[key.removesuffix("params.face_ids") + "faces"].shape[0]
            if int(value.min()) < 0 or int(value.max()) >= faces:
                raise FitError(f"{path}: field {field!r} has face ids in [{int(value.min())}, {int(value.max())}], "
                               f"the hand mesh has {faces} faces")
    return {g: n for g, (n, _) in counts.items()}


def _load_optimizers(optimizers: dict, saved: Any, path: Path) -> None:
    """Load the saved Adam states into `optimizers`, after checking each moment against its parameter."""
    if not isinstance(saved, dict) or set(saved) != set(optimizers) or any(
            not isinstance(saved[g], dict) or set(saved[g]) != set(optimizers[g]) for g in optimizers):
        raise FitError(f"{path}: field 'optimizers' does not hold one state per optimiser of the capture's model "
                       f"({sorted((g, sorted(o)) for g, o in optimizers.items())})")
    for g, opts in optimizers.items():
        for k, opt in opts.items():
            field, sd_opt = f"optimizers.{g}.{k}", saved[g][k]
            params = [p for group in opt.param_groups for p in group["params"]]
            state = sd_opt.get("state") if isinstance(sd_opt, dict) else None
            if not isinstance(state, dict):
                raise FitError(f"{path}: field {field!r} is not an optimiser state")
            for i, moments in state.items():
                if not (isinstance(i, int) and 0 <= i < len(params)) or not isinstance(moments, dict):
                    raise FitError(f"{path}: field {field!r} has a state for parameter {i!r}, the optimiser has "
                                   f"{len(params)}")
                for name, value in moments.items():
                    if not torch.is_tensor(value):
                        raise FitError(f"{path}: field '{field}.state.{i}.{name}' is {_described(value)}, expected "
                                       "a tensor")
                    if name != "step" and value.shape != params[i].shape:
                        raise FitError(f"{path}: field '{field}.state.{i}.{name}' has shape {tuple(value.shape)}, "
                                       f"its parameter {tuple(params[i].shape)}")
                    _check_finite(value, f"{field}.state.{i}.{name}", path)
            try:
                opt.load_state_dict(sd_opt)
            except (KeyError, TypeError, ValueError, RuntimeError) as exc:
                raise FitError(f"{path}: field {field!r} does not fit its optimiser ({type(exc).__name__}: "
                               f"{str(exc)[:120]})") from None


def _checked_strategy_states(saved: Any, fresh: dict, counts: dict[str, int], path: Path) -> dict:
    """The saved density-control states, each per-surfel tensor checked against its group's surfel count."""
    if not isinstance(saved, dict) or set(saved) != set(fresh) or not all(isinstance(v, dict) for v in saved.values()):
        raise FitError(f"{path}: field 'strategy_states' does not hold one state per group {sorted(fresh)}")
    for g, st in saved.items():
        for name, value in st.items():
            field = f"strategy_states.{g}.{name}"
            if torch.is_tensor(value):
                if value.ndim and g in counts and value.shape[0] != counts[g]:
                    raise FitError(f"{path}: field {field!r} has {value.shape[0]} entries, group {g!r} "
                                   f"{counts[g]} surfels")
                _check_finite(value, field, path)
            elif isinstance(value, float) and not math.isfinite(value):
                raise FitError(f"{path}: field {field!r} is {value!r}, expected a finite number")
    return saved


def _checked_counters(c: Any, frames: int, path: Path) -> dict:
    """The saved step counters, window and fit time, each checked for its type and range."""
    def count(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    if not isinstance(c, dict):
        raise FitError(f"{path}: field 'counters' is {type(c).__name__}, expected a mapping")
    for key in ("step", "window_step", "window_start", "fitted_until"):
        if not count(c.get(key)):
            raise FitError(f"{path}: field 'counters.{key}' is {c.get(key)!r}, expected an integer >= 0")
    if c["fitted_until"] > frames or c["window_start"] > frames:
        raise FitError(f"{path}: field 'counters' has fitted_until {c['fitted_until']} and window_start "
                       f"{c['window_start']}, the checkpoint covers {frames} frames")
    w = c.get("window")
    if w is not None and not (isinstance(w, (list, tuple)) and len(w) == 2 and all(count(x) for x in w)
                              and w[0] < w[1] <= frames):
        raise FitError(f"{path}: field 'counters.window' is {w!r}, expected null or [start, stop) within "
                       f"{frames} frames")
    seconds = c.get("fit_seconds")
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not 0 <= seconds < math.inf:
        raise FitError(f"{path}: field 'counters.fit_seconds' is {seconds!r}, expected a finite number >= 0")
    return c


def _numpy_rng_to_plain(state: tuple) -> tuple:
    """numpy's legacy RNG state with its key array as a tensor (the restricted
    unpickler refuses numpy arrays)."""
    name, keys, pos, has_gauss, cached = state
    return name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)


def _numpy_rng_from_plain(state: tuple) -> tuple:
    """Inverse of :func:`_numpy_rng_to_plain`."""
    name, keys, pos, has_gauss, cached = state
    return name, keys.numpy().astype(np.uint32), pos, has_gauss, cached


def _refused_global(exc: Exception) -> str | None:
    """The line of torch's refusal that names the class or callable the file
    asked for (without its advice to retry with the unsafe loader), or None
    when the file is merely not a pickle torch can read."""
    for line in str(exc).splitlines():
        if "GLOBAL" in line:
            return line.strip()
    return None


def _param_prefix(model: DyTactModel, group: str) -> str:
    if group.startswith("hand_"):
        return f"hands.{group.removeprefix('hand_')}.params"
    return f"objects.{int(group.removeprefix('object'))}.params"
