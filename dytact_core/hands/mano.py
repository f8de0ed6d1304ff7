"""Official MANO model files: a restricted loader and a MANO-format exporter.

MANO_RIGHT.pkl / MANO_LEFT.pkl are Python 2 pickles holding numpy arrays,
a scipy sparse J_regressor and chumpy `Ch` objects. They are read here with
a `pickle.Unpickler` whose `find_class` only admits numpy array/dtype/scalar
reconstruction, the scipy sparse matrix classes and chumpy classes; the last
two are mapped to inert stubs that merely keep their pickled state, from
which the arrays are rebuilt afterwards. Anything else (os.system,
builtins.eval, subprocess...) is refused with HandModelError before it can
be called, so loading a file never runs code from it.

The files cannot be shipped (licence). Their folder comes from an argument
or from the environment variable DYTACT_MANO_DIR.

A known defect of the official MANO_LEFT.pkl: its shapedirs x component
equals the right hand's instead of being mirrored. `load_mano_data` fixes it
(negates it) when the right file lies next to the left one and the defect is
present; pass `fix_left_shapedirs=False` to keep the file as it is.
"""
from __future__ import annotations

import codecs
import io
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from dytact_core.errors import HandModelError
from dytact_core.hands.procedural import HandData
from dytact_core.hands.skeleton import NUM_BETAS, NUM_JOINTS, NUM_POSE_PARAMS, PARENTS

MANO_DIR_ENV = "DYTACT_MANO_DIR"
MANO_FILES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}
# MANO stores the root's parent in kintree_table as uint32 -1.
_ROOT_PARENT = 4294967295


class _ChumpyStub:
    """Inert stand-in for any chumpy class: keeps the pickled state only."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _SparseStub:
    """Inert stand-in for a scipy sparse matrix: keeps the pickled state only."""

    format = ""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _CscStub(_SparseStub):
    format = "csc"


class _CsrStub(_SparseStub):
    format = "csr"


def _reconstructor(cls: type, base: type, state: Any) -> object:
    """Safe twin of copyreg._reconstructor: only builds the inert stubs."""
    if not (isinstance(cls, type) and issubclass(cls, (_ChumpyStub, _SparseStub))) or base is not object:
        raise pickle.UnpicklingError(f"reconstructor for {cls!r} on {base!r} is not allowed")
    return cls()


_NUMPY_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}
try:  # numpy >= 2 moved the array reconstruction helpers to numpy._core
    from numpy._core.multiarray import _reconstruct as _np_reconstruct
    from numpy._core.multiarray import scalar as _np_scalar
except ImportError:  # numpy 1.x
    from numpy.core.multiarray import _reconstruct as _np_reconstruct
    from numpy.core.multiarray import scalar as _np_scalar
_NUMPY_OBJECTS = {"_reconstruct": _np_reconstruct, "scalar": _np_scalar, "ndarray": np.ndarray, "dtype": np.dtype}
_SPARSE_MODULES = {"scipy.sparse", "scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse.csr", "scipy.sparse._csr"}
_SPARSE_STUBS = {"csc_matrix": _CscStub, "csr_matrix": _CsrStub, "csc_array": _CscStub, "csr_array": _CsrStub}


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only the data classes of a MANO file."""

    def __init__(self, file: io.BufferedIOBase, path: str) -> None:
        super().__init__(file, encoding="latin1")
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names, as pickle's own compatibility mapping would rewrite them.
        module = {"copy_reg": "copyreg", "__builtin__": "builtins"}.get(module, module)
        if (module, name) in _NUMPY_ALLOWED:
            return _NUMPY_OBJECTS[name]
        if module in _SPARSE_MODULES and name in _SPARSE_STUBS:
            return _SPARSE_STUBS[name]
        if module == "chumpy" or module.startswith("chumpy."):
            return _ChumpyStub
        if module == "copyreg" and name == "_reconstructor":
            return _reconstructor
        if module == "builtins" and name == "object":
            return object
        if module == "_codecs" and name == "encode":
            # Protocol-2 pickles written by Python 3 spell bytes as encode(str, 'latin1').
            return codecs.encode
        raise HandModelError(
            f"{self._path}: refusing to unpickle {module}.{name}: only numpy arrays, scipy sparse "
            "matrices and chumpy data are allowed in a MANO file"
        )


def _to_array(value: Any, key: str, path: str) -> Any:
    """Rebuild numpy/scipy values from the inert stubs."""
    if isinstance(value, _ChumpyStub):
        state = value.state
        if isinstance(state, dict) and "x" in state:
            return np.asarray(_to_array(state["x"], key, path))
        raise HandModelError(f"{path}: key {key!r} holds a chumpy object without array data ('x')")
    if isinstance(value, _SparseStub):
        state = value.state if isinstance(value.state, dict) else {}
        shape = state.get("_shape", state.get("shape"))
        try:
            parts = (np.asarray(state["data"]), np.asarray(state["indices"]), np.asarray(state["indptr"]))
            cls = sp.csc_matrix if value.format == "csc" else sp.csr_matrix
            return cls(parts, shape=tuple(int(s) for s in shape))
        except (KeyError, TypeError, ValueError) as exc:
            raise HandModelError(f"{path}: key {key!r} holds an unreadable sparse matrix ({exc})") from None
    return value


def read_mano_pickle(path: str | os.PathLike) -> dict[str, Any]:
    """Read a MANO pickle without executing code from it.

    Parameters
    ----------
    path : the .pkl file.

    Returns
    -------
    dict mapping the file's keys to numpy arrays, scipy sparse matrices and
    plain values (strings, numbers).
    """
    path = Path(path)
    if not path.is_file():
        raise HandModelError(f"{path}: MANO model file does not exist")
    raw = path.read_bytes()
    try:
        data = _RestrictedUnpickler(io.BytesIO(raw), str(path)).load()
    except HandModelError:
        raise
    except Exception as exc:  # any malformed stream: the message names the file
        raise HandModelError(f"{path}: not a readable MANO pickle ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict):
        raise HandModelError(f"{path}: top-level object is {type(data).__name__}, expected a dict of arrays")
    return {str(k): _to_array(v, str(k), str(path)) for k, v in data.items()}


def resolve_mano_path(side: str, mano_dir: str | os.PathLike | None = None) -> Path:
    """Path of MANO_RIGHT.pkl / MANO_LEFT.pkl from `mano_dir` or DYTACT_MANO_DIR."""
    if side not in MANO_FILES:
        raise HandModelError(f"MANO: side {side!r} is not 'left' or 'right'")
    if mano_dir is None:
        env = os.environ.get(MANO_DIR_ENV)
        if not env:
            raise HandModelError(
                f"MANO: no model folder given; pass mano_dir or set {MANO_DIR_ENV} to the folder "
                f"holding {MANO_FILES[side]} (download it from https://mano.is.tue.mpg.de)"
            )
        mano_dir = env
    folder = Path(mano_dir)
    path = folder / MANO_FILES[side]
    if not path.is_file():
        source = f"{MANO_DIR_ENV}={mano_dir}" if mano_dir == os.environ.get(MANO_DIR_ENV) else str(folder)
        raise HandModelError(f"{path}: MANO model file does not exist (folder from {source})")
    return path


def _field(raw: dict[str, Any], key: str, path: Path, shape: tuple[int | None, ...]) -> np.ndarray:
    if key not in raw:
        raise HandModelError(f"{path}: key {key!r} is missing")
    value = raw[key]
    arr = value.toarray() if sp.issparse(value) else np.asarray(value)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = tuple("*" if s is None else s for s in shape)
        raise HandModelError(f"{path}: key {key!r} has shape {arr.shape}, expected {want}")
    if arr.dtype.kind not in "fiu":
        raise HandModelError(f"{path}: key {key!r} has dtype {arr.dtype}, expected numbers")
    return arr


def mano_data_from_dict(raw: dict[str, Any], side: str, path: Path) -> HandData:
    """Validate the keys and layouts of a MANO dict and convert them to HandData."""
    v_template = _field(raw, "v_template", path, (None, 3)).astype(np.float64)
    num_v = v_template.shape[0]
    faces = _field(raw, "f", path, (None, 3)).astype(np.int64)
    if faces.min() < 0 or faces.max() >= num_v:
        raise HandModelError(f"{path}: key 'f' indexes vertices {faces.min()}..{faces.max()}, there are {num_v}")
    shapedirs = _field(raw, "shapedirs", path, (num_v, 3, None)).astype(np.float64)
    if shapedirs.shape[2] < NUM_BETAS:
        raise HandModelError(f"{path}: key 'shapedirs' has {shapedirs.shape[2]} directions, expected >= 10")
    posedirs = _field(raw, "posedirs", path, (num_v, 3, 9 * (NUM_JOINTS - 1))).astype(np.float64)
    regressor = raw.get("J_regressor")
    _field(raw, "J_regressor", path, (NUM_JOINTS, num_v))
    regressor = sp.csr_matrix(regressor, dtype=np.float64)
    weights = _field(raw, "weights", path, (num_v, NUM_JOINTS)).astype(np.float64)
    kintree = _field(raw, "kintree_table", path, (2, NUM_JOINTS)).astype(np.int64)
    parents = kintree[0].copy()
    if parents[0] in (_ROOT_PARENT, -1):
        parents[0] = -1
    if tuple(parents.tolist()) != PARENTS:
        raise HandModelError(f"{path}: key 'kintree_table' parents {parents.tolist()} are not MANO's {list(PARENTS)}")
    components = _field(raw, "hands_components", path, (None, NUM_POSE_PARAMS)).astype(np.float64)
    mean = _field(raw, "hands_mean", path, (NUM_POSE_PARAMS,)).astype(np.float64)
    return HandData(
        side=side,
        v_template=v_template,
        faces=faces,
        shapedirs=shapedirs[:, :, :NUM_BETAS],
        posedirs=posedirs,
        J_regressor=regressor,
        weights=weights,
        parents=parents,
        hands_components=components,
        hands_mean=mean,
    )


def load_mano_data(path: str | os.PathLike, side: str, fix_left_shapedirs: bool = True) -> HandData:
    """Load and validate an official (or exported) MANO pickle.

    Parameters
    ----------
    path : MANO_RIGHT.pkl or MANO_LEFT.pkl.
    side : "left" | "right".
    fix_left_shapedirs : for the left hand, negate shapedirs[:, 0] when the
        file carries the official file's defect (its x component equals the
        right hand's, found by comparing with MANO_RIGHT.pkl in the same folder).

    Returns
    -------
    HandData
    """
    path = Path(path)
    data = mano_data_from_dict(read_mano_pickle(path), side, path)
    if side == "left" and fix_left_shapedirs:
        right_path = path.with_name(MANO_FILES["right"])
        if right_path.is_file():
            right = mano_data_from_dict(read_mano_pickle(right_path), "right", right_path)
            if right.shapedirs.shape == data.shapedirs.shape and np.allclose(
                data.shapedirs[:, 0], right.shapedirs[:, 0], atol=1e-12, rtol=0
            ) and np.abs(right.shapedirs[:, 0]).max() > 0:
                fixed = data.shapedirs.copy()
                fixed[:, 0] *= -1.0
                data = HandData(**{**data.__dict__, "shapedirs": fixed})
    return data


def export_mano_pickle(model: Any, path: str | os.PathLike) -> Path:
    """Write a hand as a MANO-format pickle (official keys and layouts).

    Plain numpy arrays and a scipy.sparse.csc_matrix J_regressor, no chumpy,
    pickle protocol 4, so both this loader and smplx's MANO layer read it.
    Name the file MANO_RIGHT.pkl / MANO_LEFT.pkl for smplx to find it.

    Parameters
    ----------
    model : HandModel or HandData.
    path : output file.

    Returns
    -------
    Path of the written file.
    """
    from dytact_core.hands.model import HandModel

    if isinstance(model, HandModel):
        def np64(t: Any) -> np.ndarray:
            return t.detach().cpu().numpy().astype(np.float64)

        arrays = {
            "v_template": np64(model.v_template),
            "f": model.faces.cpu().numpy(),
            "shapedirs": np64(model.shapedirs),
            "posedirs": np64(model.posedirs),
            "J_regressor": sp.csc_matrix(np64(model.J_regressor)),
            "weights": np64(model.weights),
            "hands_components": np64(model.hands_components),
            "hands_mean": np64(model.hands_mean),
        }
    elif isinstance(model, HandData):
        arrays = {
            "v_template": model.v_template.astype(np.float64),
            "f": model.faces,
            "shapedirs": model.shapedirs.astype(np.float64),
            "posedirs": model.posedirs.astype(np.float64),
            "J_regressor": sp.csc_matrix(model.J_regressor, dtype=np.float64),
            "weights": model.weights.astype(np.float64),
            "hands_components": model.hands_components.astype(np.float64),
            "hands_mean": model.hands_mean.astype(np.float64),
        }
    else:
        raise HandModelError(f"export_mano_pickle: cannot export a {type(model).__name__}")
    parents = np.array(PARENTS, dtype=np.int64)
    parents[0] = _ROOT_PARENT
    kintree = np.stack([parents, np.arange(NUM_JOINTS)]).astype(np.uint32)
    rest_joints = np.asarray(arrays["J_regressor"] @ arrays["v_template"])
    payload = {
        **arrays,
        "f": np.asarray(arrays["f"], dtype=np.uint32),
        "kintree_table": kintree,
        "J": rest_joints,
        "bs_style": "lbs",
        "bs_type": "lrotmin",
        "hands_coeffs": np.zeros((1, arrays["hands_components"].shape[0])),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(payload, fh, protocol=4)
    return path
