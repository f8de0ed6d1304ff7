"""A LeRobot episode joined to a contacts table by timestamp.

A LeRobot dataset stores an episode as Parquet rows with a ``timestamp``
column: float seconds since the episode's start. DyTact's table
(:mod:`dytact_core.learn.parquet`) has the capture stamp ``stamp_ns``
(nanoseconds, the clock the cameras stamped). Given the capture stamp of the
episode's timestamp 0, :func:`join_lerobot` gives every episode row the
contact frame whose stamp is nearest, and refuses the join when that frame
is farther than the tolerance: a robot frame with no contact frame near it
is an error to fix (a wrong start, a gap in the capture), never a silent
match to a distant frame.
"""
from __future__ import annotations

import numpy as np

from dytact_core.errors import ConfigError


def nearest_frames(query_ns: np.ndarray, stamps_ns: np.ndarray, tolerance_ns: int) -> np.ndarray:
    """For each query stamp (Q,), the index into `stamps_ns` (N,, any order) of the nearest stamp.

    Of two equally near stamps the earlier wins. Raises ConfigError naming
    the first query whose nearest stamp is more than `tolerance_ns` away.
    """
    query = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    if tolerance_ns < 0:
        raise ConfigError(f"join: tolerance must be >= 0, got {tolerance_ns} ns")
    if stamps.size == 0:
        raise ConfigError("join: the contacts table has no frames")
    order = np.argsort(stamps, kind="stable")
    sorted_stamps = stamps[order]
    right = np.clip(np.searchsorted(sorted_stamps, query, side="left"), 0, len(stamps) - 1)
    left = np.clip(right - 1, 0, len(stamps) - 1)
    gap_left, gap_right = np.abs(query - sorted_stamps[left]), np.abs(sorted_stamps[right] - query)
    pick = np.where(gap_left <= gap_right, left, right)
    gap = np.minimum(gap_left, gap_right)
    far = np.nonzero(gap > tolerance_ns)[0]
    if far.size:
        i = int(far[0])
        raise ConfigError(f"join: row {i} (stamp {int(query[i])} ns) is {gap[i] / 1e6:.3f} ms from the nearest "
                          f"contact frame (stamp {int(sorted_stamps[pick[i]])} ns), more than the tolerance of "
                          f"{tolerance_ns / 1e6:.3f} ms ({far.size} of {query.size} rows are)")
    return order[pick]


def join_lerobot(episode, contacts, start_ns: int, tolerance_s: float, *, timestamp: str = "timestamp",
                 prefix: str = "dytact."):
    """The LeRobot `episode` (a pandas DataFrame) with the nearest contact frame's columns added.

    Parameters
    ----------
    episode : one episode's rows (e.g. ``pd.read_parquet("data/chunk-000/episode_000000.parquet")``),
        any order; the result keeps it
    contacts : the contacts table as a DataFrame (``pd.read_parquet("contacts.parquet")``)
    start_ns : the capture stamp (ns) of the episode's ``timestamp`` 0
    tolerance_s : the largest gap (seconds) between a row's stamp and its contact frame's;
        e.g. half the capture's frame period. A larger gap raises ConfigError
    timestamp : the episode's column of seconds since its start
    prefix : put before each contacts column's name (``dytact.stamp_ns``, ``dytact.right_vertex_contact`` ...)
    """
    import pandas as pd

    if timestamp not in episode.columns:
        raise ConfigError(f"join: the episode has no column {timestamp!r} (has {list(episode.columns)})")
    if "stamp_ns" not in contacts.columns:
        raise ConfigError(f"join: the contacts table has no column 'stamp_ns' (has {list(contacts.columns)})")
    seconds = np.asarray(episode[timestamp], dtype=np.float64)
    query = int(start_ns) + np.round(seconds * 1e9).astype(np.int64)
    rows = nearest_frames(query, contacts["stamp_ns"].to_numpy(), int(round(tolerance_s * 1e9)))
    matched = contacts.iloc[rows].reset_index(drop=True).add_prefix(prefix)
    matched.index = episode.index
    return pd.concat([episode, matched], axis=1)
