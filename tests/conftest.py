from pathlib import Path

import pytest

from rig.config import Scenario, load

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load(PAPER)
