"""Small simulated calibration sweeps (rig simulator, in memory) shared by the calibration tests."""

from __future__ import annotations

import pytest

from fusionloc.sim.sweep import SimulatedSweep
from fusionloc.sim.sweep import simulated_sweep as make_sweep


@pytest.fixture(scope="session")
def sweep() -> SimulatedSweep:
    return make_sweep(5, extrinsic_seed=3)


@pytest.fixture(scope="session")
def sweep_factory():
    return make_sweep
