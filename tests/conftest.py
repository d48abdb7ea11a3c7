"""Shared fixtures. The HTTP service's fixtures (real uvicorn subprocesses) live in tests/service_fixtures.py.

`sim_dataset`: three simulated scenes (seed 0), generated once per test session. The simulator's on-disk cache of
mesh voxelisations is a folder of the session, shared with the processes the tests start, so that the suite neither
reads nor writes the user's cache.
"""

import os
from pathlib import Path

import pytest

pytest_plugins = ["service_fixtures"]

SIM_SEED = 0
SIM_SCENES = 3


@pytest.fixture(scope="session", autouse=True)
def sim_cache_dir(tmp_path_factory):
    from occupancy.sim.objects import FINE_OCCUPANCY_CACHE_ENV

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(FINE_OCCUPANCY_CACHE_ENV, str(tmp_path_factory.mktemp("sim-cache")))
        yield Path(os.environ[FINE_OCCUPANCY_CACHE_ENV])


@pytest.fixture(scope="session")
def sim_dataset(tmp_path_factory) -> Path:
    """A small simulated dataset folder (scene_0000..scene_0002, split.json), seed 0, two worker processes."""
    pytest.importorskip("pybullet")
    from occupancy.sim.generate import generate_dataset

    out = tmp_path_factory.mktemp("sim") / "dataset"
    generate_dataset(out, SIM_SCENES, SIM_SEED, workers=2)
    return out
