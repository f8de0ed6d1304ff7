from __future__ import annotations

import os
import random

import pytest

# DDS stays on this machine in every test run.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.fixture
def ros_domain(monkeypatch) -> int:
    """A per-test ROS domain id, so concurrent test runs never see each other."""
    domain = random.randint(1, 100)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain
