from __future__ import annotations

import random

import numpy as np
import pytest

from dytact_core.errors import SyncError
from dytact_nodes.msg.sync import POLICIES, Synchronizer

TOPICS = ["/a", "/b", "/c"]


def feed(sync, messages):
    out = []
    for topic, stamp, payload in messages:
        out.extend(sync.add(topic, stamp, payload))
    return out


def stream(stamps_per_topic):
    """Per-topic in-order messages, payload = (topic, stamp)."""
    return {t: [(t, s, (t, s)) for s in stamps] for t, stamps in stamps_per_topic.items()}


def interleave(per_topic, rng):
    """A random interleaving that keeps each topic's own order (what reliable DDS delivers)."""
    queues = {t: list(v) for t, v in per_topic.items()}
    out = []
    while any(queues.values()):
        t = rng.choice([k for k, v in queues.items() if v])
        out.append(queues[t].pop(0))
    return out


def accounted(sync):
    return sync.emitted * len(sync.topics) + sum(sync.drops.values()) + sync.held == sync.received


def brute_force_approximate(per_topic, eps):
    """message_filters ApproximateEpsilonTime on complete per-topic lists, written as plainly as possible."""
    heads = {t: 0 for t in per_topic}
    sets = []
    while all(heads[t] < len(per_topic[t]) for t in per_topic):
        fronts = {t: per_topic[t][heads[t]][1] for t in per_topic}
        pivot_t = min(per_topic, key=lambda t: fronts[t])
        if max(fronts.values()) - fronts[pivot_t] <= eps:
            sets.append((fronts[pivot_t], dict(fronts)))
            for t in heads:
                heads[t] += 1
        else:
            heads[pivot_t] += 1
    return sets


def test_exact_complete_sets_in_order():
    per = stream({t: [10, 20, 30] for t in TOPICS})
    sync = Synchronizer(TOPICS)
    sets = feed(sync, interleave(per, random.Random(0)))
    assert [s.stamp_ns for s in sets] == [10, 20, 30]
    assert all(s.messages[t].payload == (t, s.stamp_ns) for s in sets for t in TOPICS)
    assert sum(sync.drops.values()) == 0 and accounted(sync)


@pytest.mark.parametrize("seed", range(5))
def test_exact_interleavings_agree(seed):
    rng = random.Random(seed)
    per = stream({t: sorted(rng.sample(range(0, 200, 10), 15)) for t in TOPICS})
    common = sorted(set.intersection(*(set(s for _, s, _ in v) for v in per.values())))
    sync = Synchronizer(TOPICS, queue_size=100)
    sets = feed(sync, interleave(per, rng))
    assert [s.stamp_ns for s in sets] == common
    assert accounted(sync)


def test_exact_fully_shuffled_emits_only_true_sets_monotonic():
    rng = random.Random(3)
    msgs = [m for v in stream({t: list(range(0, 100, 10)) for t in TOPICS}).values() for m in v]
    rng.shuffle(msgs)
    sync = Synchronizer(TOPICS, queue_size=100)
    sets = feed(sync, msgs)
    stamps = [s.stamp_ns for s in sets]
    assert stamps == sorted(stamps) and len(stamps) >= 1
    assert all(m.stamp_ns == s.stamp_ns for s in sets for m in s.messages.values())
    assert accounted(sync)


def test_exact_missing_message_drops_the_incomplete_set():
    per = stream({"/a": [10, 20, 30], "/b": [10, 30]})
    sync = Synchronizer(["/a", "/b"])
    sets = feed(sync, per["/a"] + per["/b"])
    assert [s.stamp_ns for s in sets] == [10, 30]
    assert sync.drops == {"unmatched": 1} and accounted(sync)


def test_exact_duplicates_and_late_are_counted():
    sync = Synchronizer(["/a", "/b"])
    feed(sync, [("/a", 10, 1), ("/a", 10, 2)])
    assert sync.drops["duplicate"] == 1
    assert len(feed(sync, [("/b", 10, 3)])) == 1
    feed(sync, [("/b", 10, 4), ("/a", 5, 5)])
    assert sync.drops == {"duplicate": 2, "late": 1} and accounted(sync)


def test_exact_queue_bound_by_count():
    sync = Synchronizer(["/a", "/b"], queue_size=3)
    feed(sync, [("/a", s, None) for s in range(10)])
    assert sync.held == 3 and sync.drops == {"queue_full": 7}
    assert [s.stamp_ns for s in feed(sync, [("/b", 9, None)])] == [9]
    assert accounted(sync)


def test_age_bound():
    for policy in ("exact", "approximate"):
        sync = Synchronizer(["/a", "/b"], policy=policy, queue_size=100, max_age_ns=25)
        feed(sync, [("/a", s, None) for s in range(0, 100, 10)])
        # newest 90: stamps < 65 are too old
        assert sync.held == 3 and sync.drops["too_old"] == 7, policy
        assert accounted(sync)


@pytest.mark.parametrize("seed", range(6))
def test_approximate_matches_brute_force_and_ignores_interleaving(seed):
    rng = np.random.default_rng(seed)
    per = {}
    for t in TOPICS:
        base = np.arange(100, 3000, 100)
        jitter = rng.integers(-20, 21, base.size)
        keep = rng.random(base.size) > 0.15  # missing messages
        per[t] = [(t, int(s), (t, int(s))) for s in np.unique((base + jitter)[keep])]
    want = brute_force_approximate(per, 25)
    for k in range(3):
        sync = Synchronizer(TOPICS, policy="approximate", epsilon_ns=25, queue_size=1000)
        sets = feed(sync, interleave(per, random.Random(seed * 10 + k)))
        got = [(s.stamp_ns, {t: m.stamp_ns for t, m in s.messages.items()}) for s in sets]
        assert got == want
        assert all(max(m.stamp_ns for m in s.messages.values()) - s.stamp_ns <= 25 for s in sets)
        assert accounted(sync)


def test_approximate_epsilon_boundary():
    sync = Synchronizer(["/a", "/b"], policy="approximate", epsilon_ns=5)
    assert [s.stamp_ns for s in feed(sync, [("/a", 100, None), ("/b", 105, None)])] == [100]
    assert feed(sync, [("/a", 200, None), ("/b", 206, None)]) == []
    assert sync.drops == {"unmatched": 1} and sync.held == 1


def test_approximate_duplicate_late_and_queue_full():
    sync = Synchronizer(["/a", "/b"], policy="approximate", epsilon_ns=5, queue_size=2)
    feed(sync, [("/a", 10, None), ("/a", 10, None)])
    assert sync.drops["duplicate"] == 1
    feed(sync, [("/b", 12, None)])
    assert sync.emitted == 1
    feed(sync, [("/b", 3, None)])
    assert sync.drops["late"] == 1
    feed(sync, [("/a", s, None) for s in (20, 30, 40)])
    assert sync.drops["queue_full"] == 1 and accounted(sync)


def test_flush_and_unknown_topic():
    sync = Synchronizer(["/a", "/b"])
    feed(sync, [("/a", 1, None), ("/a", 2, None), ("/zzz", 1, None)])
    assert sync.flush() == 2
    assert sync.drops == {"flushed": 2, "unknown_topic": 1} and sync.held == 0 and accounted(sync)


def test_single_topic_passes_through():
    sync = Synchronizer(["/a"])
    assert [s.stamp_ns for s in feed(sync, [("/a", 1, None), ("/a", 2, None)])] == [1, 2]


def test_numpy_stamps_accepted():
    sync = Synchronizer(["/a"])
    assert sync.add("/a", np.int64(7))[0].stamp_ns == 7


def frames_in_order(order, topics=TOPICS):
    """Whole frames (every topic's message at stamp 10 * j) in the order of frame indices `order`."""
    return [(t, 10 * j, (t, 10 * j)) for j in order for t in topics]


@pytest.mark.parametrize("policy", POLICIES)
def test_reorder_puts_out_of_order_frames_back_in_order(policy):
    sync = Synchronizer(TOPICS, policy=policy, epsilon_ns=2 if policy == "approximate" else 0, reorder=2)
    sets = feed(sync, frames_in_order([0, 3, 1, 4, 2]))
    assert [s.stamp_ns for s in sets] == [0, 10, 20]  # each 2 frames after it completed
    assert sync.reached_ns == 40 and sync.last_emitted == 20
    assert [s.stamp_ns for s in sync.drain()] == [30, 40]
    assert all(m.payload == (t, s.stamp_ns) for s in sets for t, m in s.messages.items())
    assert sum(sync.drops.values()) == 0 and sync.held == 0 and accounted(sync)


@pytest.mark.parametrize("policy", POLICIES)
def test_a_frame_later_than_the_reorder_buffer_is_dropped_as_late(policy):
    sync = Synchronizer(TOPICS, policy=policy, epsilon_ns=2 if policy == "approximate" else 0, reorder=1)
    sets = feed(sync, frames_in_order([0, 3, 1, 4, 2])) + sync.drain()
    assert [s.stamp_ns for s in sets] == [0, 10, 30, 40]
    assert sync.drops == {"late": len(TOPICS)} and accounted(sync)


@pytest.mark.parametrize("seed", range(4))
def test_reorder_keeps_every_frame_displaced_by_at_most_its_size(seed):
    """Each frame moved at most 3 places from its own: reorder=3 emits all of them, in order."""
    rng = random.Random(seed)
    order = sorted(range(30), key=lambda j: j + rng.uniform(0, 3.5))
    assert max(i - j for i, j in enumerate(order)) <= 3
    sync = Synchronizer(TOPICS, reorder=3)
    sets = feed(sync, frames_in_order(order)) + sync.drain()
    assert [s.stamp_ns for s in sets] == [10 * j for j in range(30)]
    assert sum(sync.drops.values()) == 0 and accounted(sync)


def test_reorder_exact_drops_an_incomplete_set_once_a_newer_one_is_emitted():
    sync = Synchronizer(["/a", "/b"], reorder=2)
    feed(sync, [("/a", 10, None), ("/a", 20, None), ("/b", 20, None), ("/a", 30, None), ("/b", 30, None)])
    assert sync.emitted == 0 and sync.held == 5 and not sync.drops  # 10 may still complete
    assert [s.stamp_ns for s in feed(sync, [("/b", 10, None)])] == [10]  # it did: 3 complete, 2 held
    assert [s.stamp_ns for s in feed(sync, [("/a", 15, None), ("/a", 40, None), ("/b", 40, None)])] == [20]
    assert sync.drops == {"unmatched": 1}  # 15 is older than 20, which went out: it can never complete
    feed(sync, [("/a", 50, None)])
    assert [s.stamp_ns for s in sync.drain()] == [30, 40]
    assert sync.flush() == 1 and sync.drops == {"unmatched": 1, "flushed": 1} and accounted(sync)
    sync = Synchronizer(["/a", "/b"], reorder=2)
    feed(sync, [("/a", 10, None), ("/a", 20, None), ("/b", 20, None), ("/b", 20, None)])
    assert sync.drops == {"duplicate": 1}  # the stamp of a complete set held back
    assert [s.stamp_ns for s in sync.drain()] == [20]
    assert sync.drops == {"duplicate": 1, "unmatched": 1} and accounted(sync)


def test_reorder_releases_complete_sets_past_the_age_bound():
    sync = Synchronizer(["/a", "/b"], reorder=5, max_age_ns=25)
    out = feed(sync, [(t, s, None) for s in (0, 10, 20, 30, 40) for t in ("/a", "/b")])
    assert [s.stamp_ns for s in out] == [0, 10]  # older than 40 - 25: out, though reorder would hold them
    assert [s.stamp_ns for s in sync.drain()] == [20, 30, 40] and accounted(sync)


def test_reached_is_the_oldest_newest_stamp_of_the_topics():
    sync = Synchronizer(["/a", "/b"])
    feed(sync, [("/a", 10, None), ("/a", 30, None)])
    assert sync.reached_ns is None
    feed(sync, [("/b", 20, None)])
    assert sync.reached_ns == 20


@pytest.mark.parametrize("kwargs, match", [
    ({"topics": []}, "non-empty"),
    ({"topics": ["/a", "/a"]}, "without repeats"),
    ({"topics": ["/a"], "policy": "fuzzy"}, "policy 'fuzzy'"),
    ({"topics": ["/a"], "policy": "approximate", "epsilon_ns": -1}, "epsilon_ns -1"),
    ({"topics": ["/a"], "epsilon_ns": 3}, "needs policy 'approximate'"),
    ({"topics": ["/a"], "queue_size": 0}, "queue_size 0"),
    ({"topics": ["/a"], "max_age_ns": -5}, "max_age_ns -5"),
    ({"topics": ["/a"], "reorder": -1}, "reorder -1 must be >= 0"),
    ({"topics": ["/a"], "policy": "approximate", "reorder": 10}, r"reorder 10 must be < queue_size 10"),
])
def test_bad_configuration(kwargs, match):
    with pytest.raises(SyncError, match=match):
        Synchronizer(**kwargs)


@pytest.mark.parametrize("stamp", [-1, 1.5, "3", True, None])
def test_bad_stamp(stamp):
    with pytest.raises(SyncError, match="not a non-negative integer"):
        Synchronizer(["/a"]).add("/a", stamp)
