"""Contacts for learning: the Parquet export (datasets, pyarrow, pandas), the LeRobot join, the PyTorch Dataset."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dytact_core.errors import ConfigError
from dytact_core.export import load_contacts
from dytact_core.learn.dataset import ContactFrames, collate_contacts, load_export
from dytact_core.learn.lerobot import join_lerobot, nearest_frames
from dytact_nodes.cli import main

pa = pytest.importorskip("pyarrow")
pd = pytest.importorskip("pandas")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def exports(processed_bag, tmp_path_factory):
    """The same output bag exported as npz, h5 and parquet (by the command line)."""
    _, out = processed_bag("learn", seed=3, window=2)
    d = tmp_path_factory.mktemp("learn")
    paths = {}
    for fmt, suffix in (("npz", "npz"), ("hdf5", "h5"), ("parquet", "parquet")):
        paths[suffix] = d / f"contacts.{suffix}"
        assert main(["export", str(out), "--format", fmt, "--out", str(paths[suffix])]) == 0
    return paths


def _frame_rows(arrays, side, t):
    """Frame t's contact rows, found the obvious way: every row whose contact_frame is t."""
    return arrays[f"{side}/contact_frame"] == t


def test_parquet_loads_with_datasets_and_pandas_and_equals_the_npz(exports, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    datasets = pytest.importorskip("datasets")
    ref = load_contacts(exports["npz"])
    T = len(ref["stamps_ns"])
    hf = datasets.load_dataset("parquet", data_files=str(exports["parquet"]), split="train",
                               cache_dir=str(tmp_path / "hf"))
    df = pd.read_parquet(exports["parquet"])
    assert len(hf) == len(df) == T
    assert set(hf.column_names) == set(df.columns) == {
        "frame", "stamp_ns", "object_poses", *(f"right_{k}" for k in (
            "contact_positions", "contact_normals", "contact_distance", "contact_value", "contact_face_id",
            "vertex_contact", "mano_global_orient", "mano_hand_pose", "mano_betas", "mano_transl"))}
    for t in range(T):
        rows = _frame_rows(ref, "right", t)
        for row in (hf[t], df.iloc[t].to_dict()):
            assert row["frame"] == t and row["stamp_ns"] == ref["stamps_ns"][t]
            for name in ("positions", "normals", "distance", "value", "face_id"):
                got = np.array([np.asarray(x) for x in row[f"right_contact_{name}"]])
                np.testing.assert_array_equal(got.reshape(ref[f"right/contact_{name}"][rows].shape),
                                              ref[f"right/contact_{name}"][rows], err_msg=name)
            np.testing.assert_array_equal(np.asarray(row["right_vertex_contact"]), ref["right/vertex_contact"][t])
            for key in ("global_orient", "hand_pose", "betas", "transl"):
                np.testing.assert_array_equal(np.asarray(row[f"right_mano_{key}"]), ref[f"right/mano_{key}"][t])
            poses = np.array([np.asarray(p) for p in row["object_poses"]]).reshape(-1, 4, 4)
            np.testing.assert_array_equal(poses, ref["object_poses"][t])
    # Everything without a frame axis is table metadata, JSON.
    meta = pa.parquet.read_schema(exports["parquet"]).metadata
    np.testing.assert_array_equal(json.loads(meta[b"dytact/right/faces"]), ref["right/faces"])
    np.testing.assert_array_equal(json.loads(meta[b"dytact/right/accumulated_vertex"]), ref["right/accumulated_vertex"])
    assert json.loads(meta[b"dytact/config"]) == json.loads(str(ref["config"]))
    assert json.loads(meta[b"dytact/tau"]) == float(ref["tau"])
    # And read back whole, the table is the npz, bit for bit.
    back = load_export(exports["parquet"])
    assert set(back) == set(ref)
    for key in ref:
        assert back[key].dtype == ref[key].dtype or ref[key].dtype.kind == back[key].dtype.kind == "U", key
        np.testing.assert_array_equal(back[key], ref[key], err_msg=key)


def test_a_fit_contacts_file_exports_to_parquet_and_back(fit_output, tmp_path):
    _, fit = fit_output
    out = tmp_path / "fit.parquet"
    assert main(["export", str(fit / "contacts.npz"), "--format", "parquet", "--out", str(out)]) == 0
    ref, back = load_contacts(fit / "contacts.npz"), load_export(out)
    assert set(back) == set(ref) and "right/accumulated_face" in back
    for key in ref:
        np.testing.assert_array_equal(back[key], ref[key], err_msg=key)
    assert main(["export", str(fit / "contacts.npz"), "--format", "parquet", "--out", str(out)]) == 2  # no overwrite


def _blocked(code: str, *modules: str) -> subprocess.CompletedProcess:
    """Run `code` in a fresh interpreter in which importing any of `modules` fails (not installed)."""
    block = ("import sys\n"
             "class Block:\n"
             f"    names = {modules!r}\n"
             "    def find_spec(self, name, path=None, target=None):\n"
             "        if name.split('.')[0] in self.names:\n"
             "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
             "sys.meta_path.insert(0, Block())\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", block + code], capture_output=True, text=True, env=env, timeout=300)


EXTRAS = ("rerun", "pyarrow", "pandas", "datasets")


def test_the_core_imports_without_the_extras():
    code = ("import dytact_core, dytact_core.export, dytact_core.pipeline, dytact_core.benchmark\n"
            "import dytact_core.viz, dytact_core.viz.heatmap, dytact_core.viz.recording, dytact_core.viz.sheet\n"
            "import dytact_core.learn, dytact_core.learn.parquet, dytact_core.learn.lerobot, dytact_core.learn.dataset\n"
            "from dytact_nodes.cli import build_parser\n"
            "build_parser()\n"
            f"loaded = sorted(m for m in sys.modules if m.split('.')[0] in {EXTRAS!r})\n"
            "print('loaded', loaded)\n")
    done = _blocked(code, *EXTRAS)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "loaded []"


def test_parquet_and_view_without_their_extras_say_how_to_install(exports, tmp_path):
    run = ("from dytact_nodes.cli import main\n"
           "sys.exit(main(sys.argv[1:]))\n")
    done = _blocked(run.replace("sys.argv[1:]", repr(["export", str(exports["npz"]), "--format", "parquet",
                                                      "--out", str(tmp_path / "x.parquet")])), "pyarrow")
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "needs pyarrow" in done.stderr and "dytact[parquet]" in done.stderr
    assert not (tmp_path / "x.parquet").exists()
    done = _blocked(run.replace("sys.argv[1:]", repr(["view", str(tmp_path), "--out", str(tmp_path / "x.rrd")])),
                    "rerun")
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "needs rerun-sdk" in done.stderr and "dytact[viz]" in done.stderr


# -- the LeRobot join ------------------------------------------------------------------------------------------

def _brute_nearest(query, stamps):
    """Index of the nearest stamp to each query, by looking at every stamp (ties: the earlier stamp)."""
    out = []
    for q in query:
        gaps = [(abs(int(q) - int(s)), int(s), i) for i, s in enumerate(stamps)]
        out.append(min(gaps)[2])
    return np.array(out)


def test_nearest_frames_matches_a_brute_force_search_on_shuffled_stamps():
    rng = np.random.default_rng(0)
    stamps = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(20_000_000, 45_000_000, 60))
    shuffled = rng.permutation(stamps)
    query = rng.integers(stamps[0] - 10_000_000, stamps[-1] + 10_000_000, 300)
    query = np.concatenate([query, stamps[:5], (stamps[:-1] + stamps[1:]) // 2])  # exact hits and midpoints
    rows = nearest_frames(query, shuffled, tolerance_ns=10**9)
    np.testing.assert_array_equal(rows, _brute_nearest(query, shuffled))


def _episode(n=30, period=1 / 30, shuffle=True, seed=1):
    """A LeRobot-like episode: float32 seconds since its start, frame and episode indices, a state column."""
    rng = np.random.default_rng(seed)
    ep = pd.DataFrame({"timestamp": (np.arange(n) * period).astype(np.float32), "frame_index": np.arange(n),
                       "episode_index": 0, "observation.state": list(rng.normal(size=(n, 4)))})
    return ep.sample(frac=1.0, random_state=seed) if shuffle else ep


def _contacts_df(stamps):
    return pd.DataFrame({"frame": np.arange(len(stamps)), "stamp_ns": stamps,
                         "right_contact_value": [[float(i)] for i in range(len(stamps))]})


def test_join_takes_the_nearest_frame_of_shuffled_and_missing_stamps():
    start = 1_765_584_000_000_000_000
    period_ns = 33_333_333
    stamps = start + np.arange(30) * period_ns + 2_000_000  # the capture runs 2 ms behind the robot
    keep = np.setdiff1d(np.arange(30), [7, 8, 20])  # dropped frames
    contacts = _contacts_df(stamps[keep]).sample(frac=1.0, random_state=3)  # any order
    episode = _episode()
    joined = join_lerobot(episode, contacts, start_ns=start, tolerance_s=0.05)
    assert list(joined.index) == list(episode.index) and list(joined["frame_index"]) == list(episode["frame_index"])
    query = start + np.round(episode["timestamp"].to_numpy(np.float64) * 1e9).astype(np.int64)
    expect = contacts.iloc[_brute_nearest(query, contacts["stamp_ns"].to_numpy())]
    np.testing.assert_array_equal(joined["dytact.stamp_ns"], expect["stamp_ns"])
    assert [v[0] for v in joined["dytact.right_contact_value"]] == [v[0] for v in expect["right_contact_value"]]
    row7 = joined[joined["frame_index"] == 7].iloc[0]  # frame 7 was dropped: its neighbour 6 is 31 ms away
    assert row7["dytact.frame"] in (6, 9) and abs(row7["dytact.stamp_ns"] - query[episode["frame_index"] == 7][0]) \
        <= 0.05e9


def test_join_refuses_a_gap_beyond_the_tolerance():
    start = 1_765_584_000_000_000_000
    stamps = start + np.arange(30) * 33_333_333
    keep = np.setdiff1d(np.arange(30), [10, 11, 12])
    with pytest.raises(ConfigError, match=r"row \d+ \(stamp .* ns\) is .* ms from the nearest contact frame .* "
                                          r"more than the tolerance of 40.000 ms"):
        join_lerobot(_episode(), _contacts_df(stamps[keep]), start_ns=start, tolerance_s=0.04)
    # A wrong episode start puts every row out of reach.
    with pytest.raises(ConfigError, match="30 of 30 rows"):
        join_lerobot(_episode(), _contacts_df(stamps), start_ns=start + 10**9 * 60, tolerance_s=0.04)
    with pytest.raises(ConfigError, match="no column 'timestamp'"):
        join_lerobot(_episode().drop(columns="timestamp"), _contacts_df(stamps), start_ns=start, tolerance_s=0.04)


# -- the PyTorch Dataset ---------------------------------------------------------------------------------------

def test_dataset_gives_the_same_frames_from_every_format(exports):
    ref = load_contacts(exports["npz"])
    sets = {k: ContactFrames(p, dtype=torch.float64) for k, p in exports.items()}
    T = len(ref["stamps_ns"])
    for frames in sets.values():
        assert len(frames) == T and frames.sides == ["right"] and frames.tau == float(ref["tau"])
        torch.testing.assert_close(frames.faces["right"], torch.from_numpy(ref["right/faces"]))
        for t in range(T):
            item = frames[t]
            rows = _frame_rows(ref, "right", t)
            assert int(item["frame"]) == t and int(item["stamp_ns"]) == ref["stamps_ns"][t]
            for name in ("positions", "normals", "distance", "value", "face_id"):
                np.testing.assert_array_equal(item[f"right/contact_{name}"].numpy(), ref[f"right/contact_{name}"][rows])
            np.testing.assert_array_equal(item["right/vertex_contact"].numpy(), ref["right/vertex_contact"][t])
            np.testing.assert_array_equal(item["object_poses"].numpy(), ref["object_poses"][t])
            np.testing.assert_array_equal(item["right/mano_transl"].numpy(), ref["right/mano_transl"][t])
    assert ContactFrames(exports["npz"])[0]["right/contact_value"].dtype == torch.float32  # the default
    with pytest.raises(ConfigError, match="unknown export format '.txt'"):
        ContactFrames(exports["npz"].with_suffix(".txt"))


def test_collate_stacks_frames_and_concatenates_points_with_their_item_index(exports):
    frames = ContactFrames(exports["parquet"])
    loader = torch.utils.data.DataLoader(frames, batch_size=3, collate_fn=collate_contacts)
    start = 0
    for batch in loader:
        items = [frames[t] for t in range(start, min(start + 3, len(frames)))]
        B = len(items)
        assert batch["stamp_ns"].shape == (B,) and batch["right/vertex_contact"].shape[0] == B
        assert batch["object_poses"].shape[:1] == (B,) and batch["object_poses"].shape[-2:] == (4, 4)
        for i, item in enumerate(items):
            mine = batch["right/contact_batch"] == i
            assert int(batch["right/contact_counts"][i]) == len(item["right/contact_value"]) == int(mine.sum())
            torch.testing.assert_close(batch["right/contact_positions"][mine], item["right/contact_positions"])
            torch.testing.assert_close(batch["right/vertex_contact"][i], item["right/vertex_contact"])
        start += B
    assert start == len(frames)


def test_metadata_is_strict_json_and_an_unknown_tau_comes_back_as_nan():
    import json

    from dytact_core.learn.parquet import _to_json

    assert json.loads(_to_json("tau", np.array(np.nan))) is None
    assert json.loads(_to_json("x", np.array([[1.0, np.inf], [np.nan, 2.0]]))) == [[1.0, None], [None, 2.0]]
    back = np.array(json.loads(_to_json("x", np.array([1.0, np.nan]))), dtype="float64")
    assert back[0] == 1.0 and np.isnan(back[1])
