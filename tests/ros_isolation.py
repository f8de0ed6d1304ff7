"""A ROS domain of its own for every test that starts nodes, unique on this machine while the test runs.

``from ros_isolation import ros_domain`` in a test module replaces the
conftest fixture of the same name: instead of a random domain (two
concurrent runs meet with probability 1/100), each test holds an exclusive
lock on ``$TMPDIR/dytact-ros-domain-<id>.lock`` for the id it uses, so two
test runs on this machine (a developer's and CI's, or two pytest
processes) never share a domain. Discovery stays on this machine
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``).
"""
from __future__ import annotations

import fcntl
import os
import random
import tempfile
from pathlib import Path

import pytest

DOMAINS = range(1, 101)  # valid on Linux with the default port mapping


def claim_domain() -> tuple[int, object]:
    """A domain id no other process on this machine holds, and the open lock file that holds it."""
    folder = Path(tempfile.gettempdir())
    for domain in random.sample(list(DOMAINS), len(DOMAINS)):
        handle = open(folder / f"dytact-ros-domain-{domain}.lock", "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        return domain, handle
    raise RuntimeError(f"every ROS domain in {DOMAINS} is held by another test process")


@pytest.fixture
def ros_domain(monkeypatch) -> int:
    """This test's own ROS domain id (set in the environment the nodes inherit)."""
    domain, handle = claim_domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    try:
        yield domain
    finally:
        handle.close()  # releases the lock
