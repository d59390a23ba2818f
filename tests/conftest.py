from pathlib import Path

import pytest

from rig.config import Scenario, load

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load(PAPER)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "can: runs on whichever CAN transport CAN_TRANSPORT names (default: a loopback bus of "
        "its own); the vcan VM runs these with CAN_TRANSPORT=socketcan:vcan0",
    )


@pytest.fixture
def can_spec() -> str:
    """The transport under test: $CAN_TRANSPORT (e.g. socketcan:vcan0) or a fresh loopback bus."""
    import os

    from tests.procs import loopback_spec

    return os.environ.get("CAN_TRANSPORT") or loopback_spec()
