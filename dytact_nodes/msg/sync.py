"""Time synchronization of several topics, replacing ``message_filters`` (not shipped as a wheel).

Pure Python, no ROS imports: messages enter as ``(topic, stamp_ns, payload)``
and leave as :class:`SyncSet` objects holding one message per topic. Two
policies, with ``message_filters``' semantics:

``exact`` (TimeSynchronizer)
    A set is emitted as soon as every topic has a message with the same
    stamp. Emitting a set discards every older incomplete set, so sets come
    out in stamp order.
``approximate`` (ApproximateEpsilonTime)
    Each topic keeps a stamp-ordered queue. Whenever every queue is
    non-empty, the queue fronts are a candidate; the pivot is the earliest
    front. If every front lies within ``epsilon_ns`` of the pivot the set is
    emitted (stamped with the pivot) and the fronts are consumed; otherwise
    the pivot message can never be matched and is dropped.

Publishers that send frames out of stamp order (0, 3, 1, 4, 2) need
``reorder`` > 0, a bounded reorder buffer: complete sets (exact) or the
newest ``reorder`` messages of each topic (approximate) are held back, so
that a frame up to ``reorder`` frames late still comes out, in stamp order.
Sets then come out ``reorder`` frames later; :meth:`Synchronizer.drain`
emits what is held at the end of the stream. ``reorder=0`` is
``message_filters``' behaviour.

Both bound their memory by count (``queue_size`` per topic) and age
(``max_age_ns`` behind the newest stamp seen); every message that does not
end up in a set is counted in :attr:`Synchronizer.drops` under its reason:

``duplicate``   same topic and stamp as a message already held or emitted
``late``        older than (or, exact policy, as old as) the last emitted set: more than
                ``reorder`` frames late
``queue_full``  pushed out by the count bound
``too_old``     pushed out by the age bound
``unmatched``   could not be matched (approximate: fronts span more than epsilon;
                exact: an older set left incomplete when a newer one was emitted)
``flushed``     still held when :meth:`Synchronizer.flush` was called
``unknown_topic``  not one of the synchronized topics

Time is integer nanoseconds.
"""
from __future__ import annotations

import bisect
import operator
from collections import Counter
from typing import Any, NamedTuple, Sequence

from dytact_core.errors import SyncError

POLICIES = ("exact", "approximate")
DROP_REASONS = ("duplicate", "late", "queue_full", "too_old", "unmatched", "flushed", "unknown_topic")


class Stamped(NamedTuple):
    """One message held by the synchronizer."""

    stamp_ns: int
    payload: Any


class SyncSet(NamedTuple):
    """One synchronized set: ``messages[topic]`` for every synchronized topic."""

    stamp_ns: int
    messages: dict[str, Stamped]


class Synchronizer:
    """Group messages from ``topics`` into sets by stamp.

    Parameters
    ----------
    topics : sequence of str
        The topics to synchronize (at least one, no repeats).
    policy : {"exact", "approximate"}
    epsilon_ns : int
        Approximate policy: largest allowed distance from the pivot (ns).
    queue_size : int
        Messages held per topic (exact: incomplete stamps held).
    max_age_ns : int, optional
        Drop held messages older than the newest stamp seen minus this (ns).
    reorder : int
        Frames a set may arrive late and still be emitted in order (0: none).
        Approximate: must be < ``queue_size``.
    """

    def __init__(
        self,
        topics: Sequence[str],
        *,
        policy: str = "exact",
        epsilon_ns: int = 0,
        queue_size: int = 10,
        max_age_ns: int | None = None,
        reorder: int = 0,
    ) -> None:
        topics = list(topics)
        if not topics or len(set(topics)) != len(topics):
            raise SyncError(f"topics {topics} must be a non-empty list without repeats")
        if policy not in POLICIES:
            raise SyncError(f"policy {policy!r} is not one of {POLICIES}")
        if int(epsilon_ns) < 0:
            raise SyncError(f"epsilon_ns {epsilon_ns} must be >= 0")
        if policy == "exact" and epsilon_ns:
            raise SyncError(f"epsilon_ns {epsilon_ns} needs policy 'approximate' (exact matches stamps)")
        if int(queue_size) < 1:
            raise SyncError(f"queue_size {queue_size} must be >= 1")
        if max_age_ns is not None and int(max_age_ns) < 0:
            raise SyncError(f"max_age_ns {max_age_ns} must be >= 0")
        if int(reorder) < 0:
            raise SyncError(f"reorder {reorder} must be >= 0")
        if policy == "approximate" and int(reorder) >= int(queue_size):
            raise SyncError(f"reorder {reorder} must be < queue_size {queue_size} (the messages it holds back "
                            "are held in the queues)")
        self.topics = topics
        self.policy = policy
        self.epsilon_ns = int(epsilon_ns)
        self.queue_size = int(queue_size)
        self.max_age_ns = None if max_age_ns is None else int(max_age_ns)
        self.reorder = int(reorder)
        self.drops: Counter[str] = Counter()
        self.emitted = 0
        self.received = 0
        self._newest: int | None = None
        self._last_emitted: int | None = None
        # approximate: per-topic stamp-ordered queues; exact: stamp -> {topic: Stamped}
        self._queues: dict[str, list[Stamped]] = {t: [] for t in topics}
        self._pending: dict[int, dict[str, Stamped]] = {}
        # exact: complete sets held back for reordering, stamp -> {topic: Stamped}, and their stamps in order
        self._complete: dict[int, dict[str, Stamped]] = {}
        self._complete_stamps: list[int] = []
        self._reached: dict[str, int] = {}  # topic -> the newest stamp it delivered

    # -- state ---------------------------------------------------------------

    @property
    def held(self) -> int:
        """Messages currently held."""
        if self.policy == "exact":
            return sum(len(v) for v in self._pending.values()) + len(self._complete) * len(self.topics)
        return sum(len(q) for q in self._queues.values())

    @property
    def last_emitted(self) -> int | None:
        """Stamp of the last emitted set (None before the first): older messages are late."""
        return self._last_emitted

    @property
    def reached_ns(self) -> int | None:
        """The newest stamp that every topic has delivered a message at or after (None until each has one).

        With ``reorder``, a set at this stamp may still be held back."""
        if len(self._reached) < len(self.topics):
            return None
        return min(self._reached.values())

    def _drop(self, reason: str, n: int = 1) -> None:
        if n:
            self.drops[reason] += n

    # -- input ---------------------------------------------------------------

    def add(self, topic: str, stamp_ns: int, payload: Any = None) -> list[SyncSet]:
        """Feed one message; return the sets it completed (usually zero or one).

        Raises
        ------
        SyncError
            ``stamp_ns`` is not a non-negative integer.
        """
        try:
            stamp = operator.index(stamp_ns)
        except TypeError:
            stamp = -1
        if isinstance(stamp_ns, bool) or stamp < 0:
            raise SyncError(f"topic {topic!r}: stamp {stamp_ns!r} is not a non-negative integer of ns")
        stamp_ns = stamp
        self.received += 1
        if topic not in self._queues:
            self._drop("unknown_topic")
            return []
        if self._last_emitted is not None and (
                stamp_ns < self._last_emitted or (self.policy == "exact" and stamp_ns == self._last_emitted)):
            self._drop("duplicate" if self.policy == "exact" and stamp_ns == self._last_emitted else "late")
            return []
        self._newest = stamp_ns if self._newest is None else max(self._newest, stamp_ns)
        self._reached[topic] = max(self._reached.get(topic, stamp_ns), stamp_ns)
        if self.policy == "exact":
            out = self._add_exact(topic, Stamped(stamp_ns, payload))
        else:
            out = self._add_approximate(topic, Stamped(stamp_ns, payload))
        return out + self._expire()

    def drain(self) -> list[SyncSet]:
        """End of stream: emit, in stamp order, the sets that ``reorder`` holds back.

        Incomplete sets older than them are dropped (``unmatched``); what is
        still held after this (incomplete sets) goes with :meth:`flush`."""
        if self.policy == "exact":
            return self._release(len(self._complete))
        return self._process(hold=0)

    def flush(self) -> int:
        """Drop everything still held (counted as ``flushed``); return how many.

        Call :meth:`drain` first to keep the complete sets ``reorder`` holds."""
        n = self.held
        self._drop("flushed", n)
        self._pending.clear()
        self._complete.clear()
        self._complete_stamps.clear()
        for q in self._queues.values():
            q.clear()
        return n

    # -- exact ---------------------------------------------------------------

    def _add_exact(self, topic: str, msg: Stamped) -> list[SyncSet]:
        slot = self._pending.get(msg.stamp_ns)
        if (slot is not None and topic in slot) or msg.stamp_ns in self._complete:
            self._drop("duplicate")
            return []
        if slot is None:
            slot = self._pending[msg.stamp_ns] = {}
        slot[topic] = msg
        if len(slot) == len(self.topics):
            del self._pending[msg.stamp_ns]
            self._complete[msg.stamp_ns] = slot
            bisect.insort(self._complete_stamps, msg.stamp_ns)
            return self._release(len(self._complete) - self.reorder)
        while len(self._pending) > self.queue_size:
            oldest = min(self._pending)
            self._drop("queue_full", len(self._pending.pop(oldest)))
        return []

    def _release(self, n: int) -> list[SyncSet]:
        """Emit the `n` oldest complete sets; incomplete sets older than one emitted can no longer be."""
        out = []
        for _ in range(max(n, 0)):
            stamp = self._complete_stamps.pop(0)
            slot = self._complete.pop(stamp)
            for older in [s for s in self._pending if s < stamp]:
                self._drop("unmatched", len(self._pending.pop(older)))
            self._last_emitted = stamp
            self.emitted += 1
            out.append(SyncSet(stamp, {t: slot[t] for t in self.topics}))
        return out

    # -- approximate ---------------------------------------------------------

    def _add_approximate(self, topic: str, msg: Stamped) -> list[SyncSet]:
        queue = self._queues[topic]
        stamps = [m.stamp_ns for m in queue]
        at = bisect.bisect_left(stamps, msg.stamp_ns)
        if at < len(queue) and queue[at].stamp_ns == msg.stamp_ns:
            self._drop("duplicate")
            return []
        queue.insert(at, msg)
        if len(queue) > self.queue_size:
            queue.pop(0)
            self._drop("queue_full")
        return self._process(self.reorder)

    def _process(self, hold: int) -> list[SyncSet]:
        """Match queue fronts while every queue has more than `hold` messages (the newest are held back)."""
        out = []
        while all(len(q) > hold for q in self._queues.values()):
            fronts = {t: q[0] for t, q in self._queues.items()}
            pivot_topic = min(self.topics, key=lambda t: fronts[t].stamp_ns)
            pivot = fronts[pivot_topic].stamp_ns
            if max(m.stamp_ns for m in fronts.values()) - pivot <= self.epsilon_ns:
                for q in self._queues.values():
                    q.pop(0)
                self._last_emitted = pivot
                self.emitted += 1
                out.append(SyncSet(pivot, fronts))
            else:
                self._queues[pivot_topic].pop(0)
                self._drop("unmatched")
        return out

    # -- age bound -------------------------------------------------------------

    def _expire(self) -> list[SyncSet]:
        """Drop incomplete sets older than the age bound; complete ones held for reordering are emitted."""
        if self.max_age_ns is None or self._newest is None:
            return []
        horizon = self._newest - self.max_age_ns
        if self.policy == "exact":
            out = self._release(bisect.bisect_left(self._complete_stamps, horizon))
            for stamp in [s for s in self._pending if s < horizon]:
                self._drop("too_old", len(self._pending.pop(stamp)))
            return out
        for q in self._queues.values():
            while q and q[0].stamp_ns < horizon:
                q.pop(0)
                self._drop("too_old")
        return []
