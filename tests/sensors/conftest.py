from __future__ import annotations

import pytest

from sensors.rig import Rig
from sim.roads import Section, corridor


@pytest.fixture(scope="session")
def road():
    """A straight 300 m two-way road, two lanes each way (lane width 3.5 m), along +x from x = 0."""
    return corridor("test", (Section(300.0),), 2, 2, 3.5).map_data()


@pytest.fixture(scope="session")
def small_rig():
    return Rig.small()
