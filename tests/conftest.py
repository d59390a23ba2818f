import fcntl
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from rig.config import Scenario, load

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load(PAPER)


#: the arms whose kernels the suite's rigs run, compiled before any test (compile_kernels)
SHIPPED = ("paper", "puma560-3", "ur5")


def pytest_configure(config: pytest.Config) -> None:
    # once, in the process that starts pytest's workers (in the vcan VM too: a rig up there that
    # compiles its own kernels loads the guest enough to lose a Zenoh status message)
    if not hasattr(config, "workerinput"):
        _compile_kernels()
    config.addinivalue_line(
        "markers",
        "alone: has the machine to itself under pytest -n (realtime runs: their figures and "
        "deadlines are the machine's); other tests wait for it, and it for them",
    )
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


@pytest.fixture(autouse=True)
def _machine_share(request: pytest.FixtureRequest) -> Iterator[None]:
    """Under pytest-xdist, a readers-writer lock over the run's workers: a test marked `alone`
    runs while no other does. The turnstile lets a waiting `alone` test in before the next
    other test (flock alone would let the others starve it)."""
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if run is None:  # one process: every test has the machine to itself
        yield
        return
    alone = request.node.get_closest_marker("alone") is not None
    folder = Path(tempfile.gettempdir()) / f"rig-tests-{run}"
    folder.mkdir(exist_ok=True)
    with open(folder / "turnstile", "a") as turnstile, open(folder / "machine", "a") as machine:
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        if alone:
            fcntl.flock(machine, fcntl.LOCK_EX)
            fcntl.flock(turnstile, fcntl.LOCK_UN)
        else:
            fcntl.flock(turnstile, fcntl.LOCK_UN)
            fcntl.flock(machine, fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(machine, fcntl.LOCK_UN)


def _compile_kernels() -> None:
    """Numba's cache filled before the tests start (a fresh clone has none), as `rig up` fills
    it before its processes start: otherwise the first rigs of a parallel run compile while
    their peers' timeouts run (a supervisor was seen waiting 10 s for a compiling controller)."""
    from rig.cli.up import compile_kernels

    for name in SHIPPED:
        compile_kernels(load(ROOT / "scenarios" / f"{name}.toml"), quiet=True)
