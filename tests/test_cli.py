"""`rig sim` end to end, as a user runs it."""

import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import PAPER


def rig(*args):
    return subprocess.run(
        [sys.executable, "-m", "rig.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_sim_prints_both_tables_for_three_controllers():
    r = rig("sim", "--scenario", str(PAPER))
    assert r.returncode == 0, r.stderr
    assert "Table 1" in r.stdout and "Table 2" in r.stdout and "RMS tracking error" in r.stdout
    for name in ("ILC", "ASL-PD", "AILC"):
        assert f"\n{name} " in r.stdout
    assert "7230.00 (7230.00)" in r.stdout  # ASL-PD max |F1| at iteration 15


def test_sim_json_and_csv_agree():
    j = json.loads(rig("sim", "-c", "AILC", "--json").stdout)
    c = list(csv.DictReader(io.StringIO(rig("sim", "-c", "AILC", "--csv").stdout)))
    assert len(j) == len(c) == 16
    assert [r["iteration"] for r in j] == list(range(16))
    assert float(c[15]["max_F1"]) == j[15]["max_F1"] == pytest.approx(5647.5, rel=1e-12)


def test_sim_reports_divergence_instead_of_garbage():
    r = rig("sim", "-c", "AILC", "--set", "payload.mass=0", "--strict")
    assert r.returncode == 2
    assert "DIVERGED in iteration 12" in r.stdout
    # Table 1's iteration 15 was never run: it shows a dash, not a number
    row = next(line for line in r.stdout.splitlines() if line.startswith("AILC  max|e1|"))
    assert row.split()[-2] == "—"


def test_sim_bad_input_is_a_clear_error():
    r = rig("sim", "--set", "sim.substeps=0")
    assert r.returncode == 1
    assert "sim.substeps" in r.stderr and "got 0" in r.stderr
    r = rig("sim", "-c", "PID")
    assert r.returncode == 1 and "no controller 'PID'" in r.stderr


def test_a_reader_that_goes_away_ends_rig_sim_quietly():
    """`rig sim --json | head -1`: no BrokenPipeError traceback."""
    p = subprocess.Popen(
        [sys.executable, "-m", "rig.cli", "sim", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    p.stdout.close()  # gone before the first line is written
    _, err = p.communicate(timeout=300)
    assert b"Traceback" not in err and b"BrokenPipe" not in err, err
    assert p.returncode in (0, 141)


BAD_INPUTS = [
    (["up", "-c", "FOO"], "no controller 'FOO'"),
    (["up", "--set", "trial.duration=1e9"], "<= 600.0 in field `trial.duration`"),
    (["up", "--set", "drives.rated_torque=[1e7,1e7]"], "in field `drives.rated_torque[0]`"),
    (["up", "--zenoh-port", "99999"], "99999 is not a port"),
    (["up", "--can", "loopback:10.0.0.1:47000"], "not a multicast address"),
    (["up", "--out", "/etc/passwd/run.mcap"], "cannot write the run's file /etc/passwd/run.mcap"),
    (["up", "--live", "0"], "0 is not a port"),
    (["up", "--watchdog-scale", "nan"], "nan is not a number above 0"),
    (["supervisor", "--watchdog-scale", "-1"], "-1 is not a number above 0"),
    (["up", "--max-late", "nan"], "nan is not a share above 0 and at most 1"),
    (["controller", "--max-late", "0", "--no-zenoh"], "0 is not a share above 0 and at most 1"),
    (["up", "--max-late", "1.5"], "1.5 is not a share above 0 and at most 1"),
    (["emulator", "--nodes", "1", "1", "--no-zenoh"], "distinct node ids"),
    (["controller", "--nodes", "1", "1", "--no-zenoh"], "distinct node ids"),
    (["controller", "--nodes", "1", "200"], "200 is not a CANopen node id"),
    (["controller", "--settle", "0", "1", "--no-zenoh"], "--settle"),
    (["emulator", "--clock", "realtime", "--timing", "ideal", "--no-zenoh"], "only with --clock lockstep"),
]


@pytest.mark.parametrize("args,needle", BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_a_bad_value_is_named_in_one_line_before_anything_starts(args, needle):
    r = subprocess.run([sys.executable, "-m", "rig.cli", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode in (1, 2), r
    assert needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "rig up: CAN" not in r.stdout  # nothing was started


def test_a_scenario_file_that_is_not_utf8_is_named(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'name = "x\x9e"\n')
    r = subprocess.run(
        [sys.executable, "-m", "rig.cli", "sim", "-s", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 1 and f"scenario {bad} is not UTF-8 text" in r.stderr, r.stderr


def test_rig_ups_watchdog_scale_stretches_the_supervisors_waits_too():
    """The VM suite at 1f3c34e: under software emulation the controller took more than the
    supervisor's 60 s to come up, and a 0.3 s trial longer than its summary wait; --watchdog-scale
    stretched only the controller's."""
    from rig import launcher
    from rig.cli import build_parser
    from rig.supervisor.run import Options

    args = build_parser().parse_args(["up", "--watchdog-scale", "20"])
    commands = launcher.commands(args, "loopback", "tcp/127.0.0.1:7447", Path("run.mcap"))
    for who in ("supervisor", "controller"):
        cmd = commands[who]
        assert cmd[cmd.index("--watchdog-scale") + 1] == "20.0", who
    o = Options().stretched(20.0)
    assert (o.wait_for_processes, o.settle_timeout, o.summary_wait_scale) == (1200.0, 400.0, 20.0)


def test_rig_ups_max_late_reaches_the_controller():
    """--max-late is the controller's (ControllerOptions.max_late): rig up hands it on as given."""
    from rig import launcher
    from rig.cli import build_parser
    from rig.cli.controller import controller_options
    from rig.config import load

    args = build_parser().parse_args(["up", "--max-late", "0.2"])
    cmd = launcher.commands(args, "loopback", "tcp/127.0.0.1:7447", Path("run.mcap"))["controller"]
    given = build_parser().parse_args(cmd[cmd.index("controller") :])
    assert controller_options(given, load(PAPER)).max_late == 0.2
