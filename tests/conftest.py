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


@pytest.fixture(scope="session")
def processed_bag(tmp_path_factory):
    """Make (input bag, output bag): a 5-frame, 2-view synthetic bag and `dytact process` of it
    (tiny preset, 2 steps per window of `window` frames) in a fresh folder named `name`, made once
    per (seed, window) in a session."""
    from dytact_core.fit import preset
    from dytact_nodes.cli.demo import synthetic_bag
    from dytact_nodes.stages.process import process

    made: dict[tuple[int, int], tuple] = {}

    def make(name: str, seed: int, window: int):
        # One bag per (seed, window), however many test modules ask: tests only read them.
        if (seed, window) not in made:
            d = tmp_path_factory.mktemp(name)
            bag = synthetic_bag(d / "in.mcap", views=2, heldout_views=0, frames=5, width=32, height=32, seed=seed)
            out = d / "out.mcap"
            process(bag, out, preset("tiny", iterations=2, window=window, threads=1), log=lambda s: None)
            made[seed, window] = bag, out
        return made[seed, window]

    return make


@pytest.fixture(scope="session")
def fit_output(tmp_path_factory):
    """(capture folder, `dytact fit` output folder): a 5-frame, 2-view synthetic capture with ground truth,
    fitted with the tiny preset (2 steps, one window); the smallest fit output the suite makes."""
    from dytact_core.capture import save_capture
    from dytact_core.synth import SynthConfig, generate_capture
    from dytact_nodes.cli import main

    d = tmp_path_factory.mktemp("fit_output")
    capture = save_capture(generate_capture(SynthConfig(views=2, heldout_views=0, frames=5, width=32, height=32,
                                                        seed=3)), d / "capture")
    assert main(["fit", str(capture), "--out", str(d / "fit"), "--preset", "tiny", "--iterations", "2",
                 "--window", "5"]) == 0
    return capture, d / "fit"
