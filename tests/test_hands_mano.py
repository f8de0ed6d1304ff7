"""MANO pickles: restricted loading, export, parity with smplx's MANO layer."""
from __future__ import annotations

import dataclasses
import io
import os
import pickle
import struct
import subprocess
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from dytact_core.errors import HandModelError
from dytact_core.hands import build_procedural_hand, export_mano_pickle, load_hand_model
from dytact_core.hands.mano import MANO_DIR_ENV, load_mano_data, read_mano_pickle, resolve_mano_path

smplx = pytest.importorskip("smplx")


def _procedural_with_posedirs(side: str) -> object:
    """The procedural hand with random smooth pose correctives, to exercise that path too."""
    data = build_procedural_hand(side)
    rng = np.random.default_rng(0 if side == "right" else 1)
    posedirs = rng.normal(size=data.posedirs.shape) * 2e-3
    return dataclasses.replace(data, posedirs=posedirs)


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mano")
    for side in ("right", "left"):
        export_mano_pickle(_procedural_with_posedirs(side), folder / f"MANO_{side.upper()}.pkl")
    return folder


def _random_inputs(batch: int, seed: int, pose_dim: int = 45):
    gen = torch.Generator().manual_seed(seed)
    return (
        0.8 * torch.randn(batch, 3, generator=gen, dtype=torch.float64),
        0.6 * torch.randn(batch, pose_dim, generator=gen, dtype=torch.float64),
        torch.randn(batch, 10, generator=gen, dtype=torch.float64),
        0.1 * torch.randn(batch, 3, generator=gen, dtype=torch.float64),
    )


@pytest.mark.parametrize("side", ["right", "left"])
def test_export_round_trip_is_exact(mano_dir, side):
    data = _procedural_with_posedirs(side)
    loaded = load_mano_data(mano_dir / f"MANO_{side.upper()}.pkl", side)
    for field in ("v_template", "faces", "shapedirs", "posedirs", "weights", "parents", "hands_components",
                  "hands_mean"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(data, field), err_msg=field)
    np.testing.assert_array_equal(loaded.J_regressor.toarray(), data.J_regressor.toarray())


@pytest.mark.parametrize("side", ["right", "left"])
def test_loader_and_smplx_agree(mano_dir, side):
    ours = load_hand_model(side=side, kind="mano", mano_dir=mano_dir, dtype=torch.float64)
    ref = smplx.MANO(model_path=str(mano_dir), is_rhand=side == "right", use_pca=False, flat_hand_mean=True,
                     dtype=torch.float64)
    orient, pose, betas, transl = _random_inputs(16, seed=2)
    out = ours(orient, pose, betas, transl)
    expected = ref(global_orient=orient, hand_pose=pose, betas=betas, transl=transl)
    assert expected.joints.shape == (16, 16, 3)  # smplx's MANO returns the 16 joints, no tips
    # 1e-5 m is the requirement; smplx's Rodrigues bias (+1e-8 rad) is the only difference.
    torch.testing.assert_close(out.vertices, expected.vertices, rtol=0, atol=1e-5)
    torch.testing.assert_close(out.joints, expected.joints, rtol=0, atol=1e-5)
    assert (out.vertices - expected.vertices).abs().max() < 1e-7


@pytest.mark.parametrize("side", ["right", "left"])
def test_pca_mean_hand_agrees_with_smplx(mano_dir, side):
    ours = load_hand_model(side=side, kind="mano", mano_dir=mano_dir, use_pca=True, num_pca_comps=6,
                           flat_hand_mean=False, dtype=torch.float64)
    ref = smplx.MANO(model_path=str(mano_dir), is_rhand=side == "right", use_pca=True, num_pca_comps=6,
                     flat_hand_mean=False, dtype=torch.float64)
    orient, pose, betas, transl = _random_inputs(8, seed=3, pose_dim=6)
    out = ours(orient, pose, betas, transl)
    expected = ref(global_orient=orient, hand_pose=pose, betas=betas, transl=transl)
    torch.testing.assert_close(out.vertices, expected.vertices, rtol=0, atol=1e-5)
    torch.testing.assert_close(out.joints, expected.joints, rtol=0, atol=1e-5)


def test_procedural_and_loaded_export_are_the_same_model(tmp_path):
    model = load_hand_model(side="left", dtype=torch.float64)
    export_mano_pickle(model, tmp_path / "MANO_LEFT.pkl")
    loaded = load_hand_model(side="left", kind="mano", mano_dir=tmp_path, dtype=torch.float64)
    inputs = _random_inputs(4, seed=4)
    torch.testing.assert_close(loaded(*inputs).vertices, model(*inputs).vertices, rtol=0, atol=0)


# --- restricted unpickler -------------------------------------------------

class _Payload:
    def __init__(self, func, args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _malicious_payloads(marker):
    return {
        "os.system": (os.system, (f"touch {marker}",)),
        "builtins.eval": (eval, (f"open({str(marker)!r}, 'w').close()",)),
        "builtins.exec": (exec, (f"open({str(marker)!r}, 'w').close()",)),
        "subprocess.call": (subprocess.call, (["touch", str(marker)],)),
        "builtins.open": (open, (str(marker), "w")),
    }


def test_the_payloads_are_live_under_plain_pickle(tmp_path):
    marker = tmp_path / "plain_marker"
    blob = pickle.dumps({"v_template": _Payload(*_malicious_payloads(marker)["os.system"])}, protocol=2)
    pickle.loads(blob)
    assert marker.exists()


@pytest.mark.parametrize("name", list(_malicious_payloads("x")))
@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_malicious_pickle_is_refused_without_running(tmp_path, name, protocol):
    marker = tmp_path / "marker"
    func, args = _malicious_payloads(marker)[name]
    path = tmp_path / "MANO_RIGHT.pkl"
    honest = {k: np.zeros((2, 3)) for k in ("v_template", "f")}
    path.write_bytes(pickle.dumps({**honest, "shapedirs": _Payload(func, args)}, protocol=protocol))
    # The module is named as the file spells it (posix for os, commands for subprocess at protocol 0).
    with pytest.raises(HandModelError, match=rf"MANO_RIGHT\.pkl: refusing to unpickle [\w.]+\.{func.__name__}:"):
        read_mano_pickle(path)
    assert not marker.exists()


def test_reconstructor_cannot_build_arbitrary_classes(tmp_path):
    import copyreg

    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps(_Payload(copyreg._reconstructor, (np.ndarray, np.dtype, None)), protocol=0))
    with pytest.raises(HandModelError, match=r"bad\.pkl: not a readable MANO pickle .*reconstructor"):
        read_mano_pickle(path)


class _Py2Pickler(pickle._Pickler):
    """Writes str and bytes as Python 2 `str` (BINSTRING), like a 2.7 pickle."""

    dispatch = pickle._Pickler.dispatch.copy()

    def _save_py2_str(self, obj):
        raw = obj.encode("latin1") if isinstance(obj, str) else obj
        if len(raw) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(raw)]) + raw)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(raw)) + raw)
        self.memoize(obj)

    dispatch[str] = _save_py2_str
    dispatch[bytes] = _save_py2_str


@pytest.fixture()
def fake_chumpy(monkeypatch):
    """A stand-in `chumpy.ch.Ch` class, present only while the test file is written."""
    chumpy = types.ModuleType("chumpy")
    ch = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x
            self.label = "shapedirs"

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    ch.Ch = Ch
    chumpy.ch = ch
    monkeypatch.setitem(sys.modules, "chumpy", chumpy)
    monkeypatch.setitem(sys.modules, "chumpy.ch", ch)
    return Ch


def _official_like_dict(data, chumpy_cls):
    """The layout of the official files: chumpy shapedirs, csc J_regressor, uint32 kintree."""
    parents = data.parents.astype(np.int64)
    parents[0] = 4294967295
    return {
        "v_template": data.v_template,
        "f": data.faces.astype(np.uint32),
        "shapedirs": chumpy_cls(data.shapedirs),
        "posedirs": data.posedirs,
        "J_regressor": sp.csc_matrix(data.J_regressor),
        "weights": data.weights,
        "kintree_table": np.stack([parents, np.arange(16)]).astype(np.uint32),
        "hands_components": data.hands_components,
        "hands_mean": data.hands_mean,
        "bs_style": "lbs",
    }


@pytest.mark.parametrize("protocol", [0, 2])
def test_python2_chumpy_pickle_loads(tmp_path, fake_chumpy, protocol):
    data = build_procedural_hand("right")
    buf = io.BytesIO()
    _Py2Pickler(buf, protocol=protocol).dump(_official_like_dict(data, fake_chumpy))
    # Python 2 era module paths.
    blob = buf.getvalue().replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    blob = blob.replace(b"scipy.sparse._csc", b"scipy.sparse.csc").replace(b"copyreg", b"copy_reg")
    assert b"chumpy.ch" in blob and b"scipy.sparse.csc\n" in blob
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(blob)
    sys.modules.pop("chumpy.ch")
    loaded = load_mano_data(path, "right")
    np.testing.assert_array_equal(loaded.shapedirs, data.shapedirs)
    np.testing.assert_array_equal(loaded.J_regressor.toarray(), data.J_regressor.toarray())
    np.testing.assert_array_equal(loaded.parents, data.parents)
    assert read_mano_pickle(path)["bs_style"] == "lbs"


def test_left_shapedirs_defect_is_fixed(tmp_path):
    right = build_procedural_hand("right")
    left = build_procedural_hand("left")
    export_mano_pickle(right, tmp_path / "MANO_RIGHT.pkl")
    broken = left.shapedirs.copy()
    broken[:, 0] = right.shapedirs[:, 0]  # the official MANO_LEFT.pkl defect
    export_mano_pickle(dataclasses.replace(left, shapedirs=broken), tmp_path / "MANO_LEFT.pkl")
    fixed = load_mano_data(tmp_path / "MANO_LEFT.pkl", "left")
    np.testing.assert_array_equal(fixed.shapedirs, left.shapedirs)
    kept = load_mano_data(tmp_path / "MANO_LEFT.pkl", "left", fix_left_shapedirs=False)
    np.testing.assert_array_equal(kept.shapedirs, broken)


# --- missing files and malformed contents --------------------------------

def test_missing_folder_names_the_env_var(monkeypatch):
    monkeypatch.delenv(MANO_DIR_ENV, raising=False)
    with pytest.raises(HandModelError, match=rf"pass mano_dir or set {MANO_DIR_ENV}.*MANO_LEFT\.pkl"):
        load_hand_model(side="left", kind="mano")


def test_env_folder_without_file(monkeypatch, tmp_path):
    monkeypatch.setenv(MANO_DIR_ENV, str(tmp_path))
    with pytest.raises(HandModelError, match=rf"MANO_RIGHT\.pkl: MANO model file does not exist .*{MANO_DIR_ENV}="):
        resolve_mano_path("right")


def test_argument_folder_without_file(tmp_path):
    with pytest.raises(HandModelError, match=r"nowhere/MANO_RIGHT\.pkl: MANO model file does not exist"):
        load_hand_model(kind="mano", mano_dir=tmp_path / "nowhere")


def test_env_folder_is_used(monkeypatch, mano_dir):
    monkeypatch.setenv(MANO_DIR_ENV, str(mano_dir))
    assert load_hand_model(side="left", kind="mano").source == str(mano_dir / "MANO_LEFT.pkl")


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("f"), r"key 'f' is missing"),
        (lambda d: d.update(weights=d["weights"][:, :15]), r"key 'weights' has shape \(\d+, 15\), expected"),
        (lambda d: d.update(posedirs=d["posedirs"][:, :, :130]), r"key 'posedirs' has shape"),
        (lambda d: d.update(kintree_table=np.zeros((2, 16), dtype=np.uint32)), r"kintree_table' parents"),
        (lambda d: d.update(f=d["f"] + 5000), r"key 'f' indexes vertices"),
    ],
)
def test_malformed_contents_are_reported(tmp_path, mutate, message):
    path = tmp_path / "MANO_RIGHT.pkl"
    export_mano_pickle(build_procedural_hand("right"), path)
    content = read_mano_pickle(path)
    mutate(content)
    path.write_bytes(pickle.dumps(content, protocol=4))
    with pytest.raises(HandModelError, match=message):
        load_mano_data(path, "right")


def test_truncated_and_non_dict_files(tmp_path):
    path = tmp_path / "MANO_RIGHT.pkl"
    export_mano_pickle(build_procedural_hand("right"), path)
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(HandModelError, match=r"MANO_RIGHT\.pkl: not a readable MANO pickle"):
        read_mano_pickle(path)
    path.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(HandModelError, match="top-level object is list"):
        read_mano_pickle(path)
