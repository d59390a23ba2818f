"""Values a user sets, frames a drive sends and files a user hands over (issue 24's last rows):
each is refused in one line, before anything starts, or taken as what it is. No traceback."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator, Sequence

import pytest

from rig import bounds
from rig.cli.common import run_files
from rig.config import load
from rig.controller.inbox import Inbox
from rig.drive.frame import Frame
from rig.errors import ScenarioError
from rig.supervisor.run import paper_conditions
from rig.tables import report
from rig.tables.results import IterationResult
from tests.conftest import PAPER
from tests.procs import ROOT


def rig(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rig.cli", *args], capture_output=True, text=True, timeout=120, cwd=ROOT
    )


def one_line(r: subprocess.CompletedProcess[str], needle: str) -> None:
    assert r.returncode == 1, r
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert needle in r.stderr, r.stderr


@pytest.mark.parametrize(
    ("override", "named"),
    [
        ("sim.period=1e-9", "a trial of 2000000000 samples"),  # was: ~15 GiB, the OOM killer
        ("sim.period=5e-324", "a trial of more samples"),
        ("sim.substeps=100000000", "sim.substeps 100000000 is beyond the bound of 1000"),  # was: no bound
        ("iterations.last=100001", "iterations.last 100001 is beyond the bound of 100000"),
        (
            "trial.trajectory.radius=1e308",
            "trial.trajectory leaves the arm's reach",
        ),  # was: a ValueError traceback
        (
            "trial.trajectory.radius=0.9",
            "trial.trajectory leaves the arm's reach (0..2 m from the base) at t = 0 s",
        ),
        (
            "initial.position=[5.0, 0.0]",
            "the start state (initial.position): point (5.0, 0.0) is out of reach",
        ),
    ],
)
def test_a_value_beyond_what_it_costs_or_out_of_reach_is_one_line_in_sim_and_up(override, named):
    one_line(rig("sim", "--set", override), named)
    r = rig("up", "--set", override)
    one_line(r, named)
    assert "rig up: CAN" not in r.stdout  # refused before anything started


def test_the_bounds_leave_the_paper_and_the_longest_trial_alone():
    assert load(PAPER).samples == 2001
    assert load(PAPER, ["trial.duration=600"]).samples <= bounds.max_trial_samples(2, 2)
    assert bounds.beyond(2000.0, 1, 15, 16, 2, 2) is None
    # a bigger arm's trace row costs more: its bound is lower
    assert bounds.max_trial_samples(6, 6) < bounds.max_trial_samples(2, 2)
    with pytest.raises(ScenarioError, match="iterations of 600001 samples are beyond the bound"):
        load(PAPER, ["trial.duration=600", "iterations.last=1000"])


class CountingResults(Sequence[IterationResult]):
    """A run's results that count how often they are walked."""

    def __init__(self, items: list[IterationResult]) -> None:
        self.items, self.walks = items, 0

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i):  # type: ignore[no-untyped-def]
        return self.items[i]

    def __iter__(self) -> Iterator[IterationResult]:
        self.walks += 1
        return iter(self.items)


def test_the_tables_walk_a_runs_results_a_bounded_number_of_times_whatever_their_number():
    """The issue: `iterations.last=100000` took ~6 minutes to format, each cell scanning the
    results. Now the walks do not grow with the iterations: formatting is linear."""
    walks = []
    for n in (10, 1000):
        results = CountingResults(
            [
                IterationResult(
                    iteration=i,
                    kp=(1.0, 1.0),
                    kd=(1.0, 1.0),
                    payload=0.0,
                    disturbance=False,
                    status="completed",
                    diverged_at=None,
                    max_e=(0.1, 0.1),
                    rms_e=(0.1, 0.1),
                    max_F=(1.0, 1.0),
                    max_tau=(1.0, 1.0),
                )
                for i in range(n)
            ]
        )
        text = report.text([report.ControllerRun("AILC", results)], [1, 5])
        assert text.rstrip().splitlines()[-1].split() == [str(n - 1), "0.10000", "0.10000"]
        walks.append(results.walks)
    assert walks[0] == walks[1] < 10, walks


def test_an_emcy_of_the_wrong_length_is_counted_like_any_emcy():
    box = Inbox((1, 2))
    for data in (bytes([0x30, 0x81, 0x11]), bytes([0x10, 0x82]), b"", bytes(range(9))):  # DLC 3, 2, 0, 9
        assert not box.frame(Frame(0x081, data))
    assert box.take_emcys() == [(0, 0x8130), (0, 0x8210), (0, 0x0000), (0, 0x0100)]  # joint 1, node 1


def test_rig_report_tells_an_empty_or_foreign_file_from_an_unfinished_run(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    one_line(rig("report", str(empty)), f"{empty} is empty (0 bytes): not a run's file")
    one_line(rig("report", str(PAPER)), "is not an MCAP file (it begins b'# The pa'")


def test_the_paper_conditions_name_the_saturation_the_drives_apply():
    text = paper_conditions(load(PAPER))
    assert "0x6072 (3276.7, 3276.7 N m at the joints; rated torque 100, 100 N m)" in text, text


def test_run_files_are_never_another_runs(tmp_path):
    out = tmp_path / "runs" / "paper-AILC-20261217-101010.mcap"
    out.parent.mkdir()
    first, logs1 = run_files(out, ("emulator", "controller"), numbered=True)
    second, logs2 = run_files(out, ("emulator", "controller"), numbered=True)  # the same second
    assert first == out and second.name == "paper-AILC-20261217-101010-2.mcap"
    assert (
        logs2["emulator"].name == "paper-AILC-20261217-101010-2.emulator.log" and logs2["emulator"].exists()
    )
    with pytest.raises(ScenarioError, match="exists: a run never writes over another's files"):
        run_files(out, ("emulator", "controller"), numbered=False)  # a name given, and taken
    assert set(logs1.values()) | set(logs2.values()) == {p for p in out.parent.iterdir()}  # nothing else made
