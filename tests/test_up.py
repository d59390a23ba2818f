"""The whole rig as three OS processes over the loopback transport (the headline tests)."""

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import can
import msgspec
import pytest
from mcap.reader import make_reader

from rig import messages as m
from rig.config import load
from rig.controller.options import ControllerOptions
from rig.offline.simulate import controllers, simulate
from rig.supervisor import report
from tests.conftest import PAPER
from tests.procs import free_port, kill_left, loopback_spec, start, stop
from tests.rig_helpers import equal_per_sample, mirrored


def up_args(tmp_path, name, port):
    return [
        "up",
        "--scenario",
        str(PAPER),
        "--can",
        loopback_spec(),
        "--zenoh-port",
        str(port),
        "--rig-id",
        f"up{port}",
        "--out",
        str(tmp_path / f"{name}.mcap"),
        "-q",
        "-c",
        name,
    ]


def _port():
    return free_port()


#: a trial of a quarter of the paper's (501 samples), for the lockstep tests whose claim is about
#: each sample, or the trials' sequence (a fault, a retry, the bus's frames), not the trial's length
QUARTER = "trial.duration=0.5"


#: the paper's whole run for AILC; for ASL-PD the claim (the same bits as the offline twin, per
#: sample) holds as well in its first four iterations, of quarter-length trials, at a sixteenth of
#: the samples (the rig's path is the same for both schemes but for the gains the supervisor sends)
@pytest.mark.parametrize(("name", "last"), [("AILC", 15), ("ASL-PD", 3)])
def test_rig_up_lockstep_equals_the_offline_twin(tmp_path, name, last):
    sets = [f"iterations.last={last}", f"iterations.report=[1,{last}]", QUARTER] if last < 15 else []
    p = start(*up_args(tmp_path, name, _port()), *[a for s in sets for a in ("--set", s)])
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out
    twin = mirrored(load(PAPER, sets), last)
    ref = simulate(twin, controllers(twin, [name])[0], keep_traces=True)
    path = tmp_path / f"{name}.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        sums, tried = {}, 0
        for _, _, msg in reader.iter_messages(topics=["/controller/iteration"]):
            s = msgspec.json.decode(msg.data, type=m.IterationSummary)
            sums[s.iteration] = s  # the last attempt (a trial stopped on a fault is tried again)
            tried += s.samples
        counts = {md.name: md.metadata for md in reader.iter_metadata()}["message counts"]
        stats = reader.get_summary().statistics
    assert sorted(sums) == list(range(last + 1))
    for it in ref.iterations:
        got = sums[it.iteration]
        assert not got.aborted, got.reason
        # exact: the same kernels in the same order of operations on the same time grid
        assert (got.max_e, got.rms_e, got.max_F, got.max_tau) == (it.max_e, it.rms_e, it.max_F, it.max_tau)
    # and sample by sample: every logged sample equals the offline trace's row, to the bit
    equal_per_sample(path, ref.traces)
    assert {
        "/controller/sample",
        "/controller/iteration",
        "/controller/event",
        "/controller/status",
        "/emulator/truth",
        "/emulator/status",
        "/tf",
        "/log",
        "/paths",
        "/arm/geometry",
    } <= topics
    # nothing received is missing from the file, and every sample published was received
    for k, v in counts.items():
        if k.startswith("received "):
            assert counts["written " + k.removeprefix("received ")] == v
    assert int(counts["written /controller/sample"]) == tried >= (last + 1) * twin.samples
    assert stats.message_count == sum(int(v) for k, v in counts.items() if k.startswith("written "))
    # rig report, from the samples, reproduces the numbers rig up printed
    data = report.read(path)
    assert data.error is None
    for r in report.iteration_results(data):
        assert r.max_e == pytest.approx(sums[r.iteration].max_e, abs=1e-12)
        assert r.rms_e == pytest.approx(sums[r.iteration].rms_e, rel=1e-9)
    assert f"{sums[last].max_e[0]:.4f}" in out and "Table 2" in out
    # and its figures: the paths and the errors per iteration, as PNG files
    figs = report.figures(data, tmp_path / "figures", name)
    assert [f.name for f in figs] == [f"{name}-paths.png", f"{name}-errors.png"]
    assert all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in figs)


def test_ctrl_c_stops_all_three_and_leaves_a_valid_file(tmp_path):
    """SIGINT to rig up's whole process group, as a terminal's Ctrl-C sends it."""
    p = start(*up_args(tmp_path, "AILC", _port()), new_session=True)
    deadline = time.monotonic() + 120
    path = tmp_path / "AILC.mcap"
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 1_000_000):
        time.sleep(0.2)
    t0 = time.monotonic()
    os.killpg(p.pid, signal.SIGINT)
    out, _ = p.communicate(timeout=30)
    code = p.returncode
    assert time.monotonic() - t0 < 8, out
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None
        n = sum(1 for _ in reader.iter_messages(topics=["/controller/sample"]))
    assert n > 1000
    assert code == 128 + signal.SIGINT, out  # stopped by a signal, as a shell reports it


def _three(tmp_path, port):
    spec, hub, rid = loopback_spec(), f"tcp/127.0.0.1:{port}", f"k{port}"
    common = ["--can", spec, "--rig-id", rid]
    path = tmp_path / "run.mcap"
    sup = start(
        "supervisor",
        "--scenario",
        str(PAPER),
        "--rig-id",
        rid,
        "--zenoh-listen",
        hub,
        "--out",
        str(path),
        "--emulator",
        "yes",
    )
    emu = start("emulator", *common, "--zenoh-connect", hub)
    ctl = start("controller", *common, "--zenoh-connect", hub)
    return sup, emu, ctl, path


def _wait_for_iteration(path, n, timeout=120):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size > n * 600_000:
            return
        time.sleep(0.1)
    raise AssertionError("the run did not get going")


def test_killing_the_controller_aborts_the_run_and_faults_the_drives(tmp_path):
    sup, emu, ctl, path = _three(tmp_path, _port())
    try:
        _wait_for_iteration(path, 1)  # mid-run, as the supervisor's test below: the drives enabled
        ctl.send_signal(signal.SIGKILL)
        ctl.wait(10)
        code, out = (
            stop(sup, signal.SIGINT, timeout=30) if sup.poll() is None else (sup.wait(), sup.communicate()[0])
        )
        # past the drives' master-heartbeat window, which lockstep makes 3 s
        time.sleep(ControllerOptions().lockstep_heartbeat_ms / 1000 + 1.0)
        _, emu_out = stop(emu, signal.SIGINT)
    finally:
        kill_left(sup, emu, ctl)
    assert "controller disappeared" in out, out
    # both drives fault on the lost master's heartbeat (0x8130); lockstep has no SYNC watchdog
    assert "EMCY sent 0x8130: 2" in emu_out, emu_out
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        logs = [msgspec.json.decode(msg.data) for _, _, msg in reader.iter_messages(topics=["/log"])]
    assert any("controller" in e["message"] and e["level"] >= 4 for e in logs)


def test_killing_the_supervisor_quick_stops_the_controller(tmp_path):
    sup, emu, ctl, path = _three(tmp_path, _port())
    try:
        _wait_for_iteration(path, 1)
        sup.send_signal(signal.SIGKILL)
        sup.wait(10)
        time.sleep(2.0)
        _, ctl_out = stop(ctl, signal.SIGINT)
        stop(emu, signal.SIGINT)
    finally:
        kill_left(sup, emu, ctl)
    assert "supervisor lost: quick stop" in ctl_out, ctl_out


def test_without_an_emulator_the_supervisor_moves_to_start_and_waits_to_settle(tmp_path):
    """What a rig with real drives does: no reset, a joint move and a settle check per iteration."""
    port = _port()
    spec, hub, rid = loopback_spec(), f"tcp/127.0.0.1:{port}", f"n{port}"
    path = tmp_path / "run.mcap"
    short = ["--scenario", str(PAPER), "--set", "iterations.last=1", "--set", "iterations.report=[1]"]
    sup = start(
        "supervisor", *short, "--rig-id", rid, "--zenoh-listen", hub, "--out", str(path), "--emulator", "no"
    )
    emu = start("emulator", *short, "--can", spec, "--rig-id", f"other{port}", "--no-zenoh")  # drives only
    ctl = start("controller", *short, "--can", spec, "--rig-id", rid, "--zenoh-connect", hub)
    try:
        out, _ = sup.communicate(timeout=180)
    finally:
        for p in (ctl, emu):
            stop(p, signal.SIGINT)
        kill_left(sup)
    assert sup.returncode == 0, out
    assert "return-to-start move" in out
    data = report.read(path)
    assert sorted(data.summaries) == [0, 1] and not any(s.aborted for s in data.summaries.values())
    # each trial started at rest at the start pose (within the settle tolerance), not exactly
    first = min(data.samples[1], key=lambda s: s.k)
    assert abs(first.qd[0]) < 0.05 and abs(first.qd[1]) < 0.05


def _summaries(path):
    with open(path, "rb") as f:
        return [
            msgspec.json.decode(msg.data, type=m.IterationSummary)
            for _, _, msg in make_reader(f).iter_messages(topics=["/controller/iteration"])
        ]


SHORT = ["--set", "iterations.last=3", "--set", "iterations.report=[1,3]"]
#: SHORT of QUARTER's trials
QUICK = [*SHORT, "--set", QUARTER]


def test_a_trial_stopped_by_a_fault_is_retried_and_the_run_equals_an_undisturbed_one(paper, tmp_path):
    """The emulated drives go silent in iteration 2 (as a drive dropping off the bus): the
    trial aborts, the rig recovers (reset, fault reset, enable) and runs iteration 2 again with
    the learning memory unchanged. In lockstep the numbers are then those of a run without the
    fault, to the last bit: the offline twin's, which an undisturbed lockstep run equals
    (test_rig_up_lockstep_equals_the_offline_twin)."""
    args = up_args(tmp_path, "AILC", _port())
    path = tmp_path / "faulted.mcap"
    args[args.index("--out") + 1] = str(path)
    p = start(*args, *QUICK, "--inject-silence", "2", "300", "20")
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out
    faulted = _summaries(path)
    assert [(s.iteration, s.attempt, s.aborted) for s in faulted] == [
        (0, 0, False),
        (1, 0, False),
        (2, 0, True),
        (2, 1, False),
        (3, 0, False),
    ]
    stopped = faulted[2]
    # silent from sample 300: in lockstep the first missing TPDO stops the trial (exact or nothing)
    assert stopped.fault == "timing" and "no TPDO for 1 cycles" in stopped.reason and stopped.samples == 300
    twin = mirrored(load(PAPER, [QUARTER]), 3)
    assert stopped.samples < twin.samples  # the silence came inside the trial, not after it
    ref = simulate(twin, controllers(twin, ["AILC"])[0], keep_traces=True)
    done = [s for s in faulted if not s.aborted]
    assert [(s.max_e, s.rms_e, s.max_F, s.max_tau) for s in done] == [
        (it.max_e, it.rms_e, it.max_F, it.max_tau) for it in ref.iterations
    ]
    equal_per_sample(path, ref.traces)  # each iteration's last attempt, sample by sample
    assert "retries: 1 in 1 iteration(s)" in out
    assert "iteration 2, attempt 1: node 1: no TPDO for 1 cycles" in out
    # every message of the faulted run (aborted summaries, drives in fault) against its schema
    checked = check_against_schemas(path)
    assert {"/emulator/status", "/controller/status", "/controller/iteration", "/tf", "/log"} <= set(checked)
    # rig report takes each iteration's last attempt: the tables of the summaries that completed
    got = {r.iteration: r.max_e for r in report.iteration_results(report.read(path))}
    assert got == {s.iteration: s.max_e for s in done}


def test_with_no_attempts_left_the_run_stops_and_names_the_fault(tmp_path):
    args = up_args(tmp_path, "AILC", _port())
    p = start(*args, *QUICK, "--inject-silence", "1", "100", "20", "--attempts", "1")
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 3, out
    assert "iteration 1 aborted: node 1: no TPDO for 1 cycles" in out
    assert "no attempt left of 1" in out


def _size(path: Path) -> int | None:
    return path.stat().st_size if path.exists() else None


def _child(parent: int, name: str) -> int:
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    argv = f.read().split(b"\0")
            except OSError:
                continue
            if ppid == parent and name.encode() in argv:
                return int(d)
    raise AssertionError(f"no {name} process under {parent}")


def _realtime_run_or_skip(args: list[str], what: str) -> str:
    """A realtime run of SHORT with these rig up arguments, its output; where the machine does
    not hold the rig's 1 kHz (a noisy shared host), a skip that says why."""
    p = start(*args, *SHORT, "--clock", "realtime")
    try:
        out, _ = p.communicate(timeout=180)
    finally:
        kill_left(p)
    if p.returncode != 0:
        said = [x.strip() for x in out.splitlines() if "error:" in x or "attempt " in x]
        pytest.skip(f"{what} does not complete on this machine: {' | '.join(said[-3:])}")
    return out


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    """An undisturbed realtime run of SHORT (AILC), its file: made once for the realtime tests
    below, which each ran this very configuration before (the stall tests as their gate, the
    other for its trials' first samples). Made when a test first calls it, not at the fixture's set-up:
    a module's fixture is set up before conftest's _machine_share takes the test's `alone` lock.
    Where the run does not complete (the machine does not hold 1 kHz), all skip on that one
    run's word, saying why. (None is `can`-marked: the VM suite, whose emulated CPU does not hold
    1 kHz, does not run them.)"""
    made: dict[str, object] = {}

    def run():
        if "run" not in made:
            tmp = tmp_path_factory.mktemp("realtime")
            try:
                _realtime_run_or_skip(up_args(tmp, "AILC", _port()), "an undisturbed realtime run")
            except pytest.skip.Exception as skipped:
                made["run"] = skipped
                raise
            made["run"] = tmp / "AILC.mcap"
        if isinstance(made["run"], pytest.skip.Exception):
            pytest.skip(made["run"].msg)
        return made["run"]

    return run


def _out_of_attempts_by_machine_stalls(out: str) -> str | None:
    """The line saying a run ran out of attempts on a machine stall, if it did: a noisy shared
    host (CI builds its VM image beside the host suite) can stall both processes by 30-40 ms a
    second, and holding the rig's 1 kHz there is the realtime issue's, not these tests'."""
    lines = out.splitlines()
    for ended, then in zip(lines, lines[1:], strict=False):
        if "no attempt left" in then and "(machine stall of" in ended:
            return ended.strip()
    return None


def _until_iteration_0(p: subprocess.Popen[str]) -> list[str]:
    """rig up's output up to a row of the live table for iteration 0 (its first try, or a later
    one after a stall)."""
    lines: list[str] = []
    while not any(x.split()[:1] == ["0"] and len(x.split()) >= 13 for x in lines):
        line = p.stdout.readline()
        assert line, "".join(lines)
        lines.append(line)
    return lines


#: a process stopped (SIGSTOP) in a realtime run: for how long, and the retry line that must name
#: it, with the other process as it was beside it. The emulator: late by the 50 ms it stood still
#: (less the 0.5 ms its loop may wait anyway), the controller on time or late by less behind it
#: (they share a CPU, and the emulator catches up on its queue first). The controller: late by
#: its 300 ms and its own late cycles counted; the emulator, whose loop it starved of SYNCs, is
#: the consequence, not the cause (issue 24: once blamed in 3 of 8 runs).
STALLS = {
    "emulator": (0.05, r"emulator late by ([\d.]+) ms.*\(controller (?:on time|late by ([\d.]+) ms)\)"),
    "controller": (0.3, r"controller late by ([\d.]+) ms.*\(emulator (?:on time|late by ([\d.]+) ms)\)"),
}


@pytest.mark.alone
@pytest.mark.xdist_group("realtime_up")  # one worker makes realtime_run, for all three
@pytest.mark.parametrize("stopped", sorted(STALLS))
def test_realtime_survives_a_stalled_process_and_names_it(tmp_path, realtime_run, stopped):
    """The emulator stopped for 50 ms, or the controller for 300 ms (SIGSTOP): longer than any
    drive's window, so a trial or the move before it stops; the rig recovers, tries again and
    names the process that stood still. A machine stall during the run is survived the same
    way (and named as such).

    Only where the machine holds the rig's 1 kHz at all: an undisturbed realtime run first, and
    where even that cannot complete (a noisy shared host), a skip that says why. Holding it on
    such a host is the realtime issue's (bench/bench_realtime.py measures it). The undisturbed
    run is realtime_run: the run below, without its stall."""
    realtime_run()
    seconds, named_as = STALLS[stopped]
    args = [a for a in up_args(tmp_path, "AILC", _port()) if a != "-q"]
    p = start(*args, *SHORT, "--clock", "realtime")
    try:
        lines = _until_iteration_0(p)
        time.sleep(1.0)  # into the move to the start or the trial of iteration 1
        pid = _child(p.pid, stopped)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(seconds)
        os.kill(pid, signal.SIGCONT)
        rest, _ = p.communicate(timeout=120)
    finally:
        kill_left(p)
    out = "".join(lines) + rest
    retries = [x for x in out.splitlines() if x.startswith("  iteration ") and " -- " in x]
    assert retries, out
    import re

    named = [re.search(named_as, x) for x in retries]
    stood = 1000 * seconds - 1
    assert any(g and float(g[1]) >= stood and (g[2] is None or float(g[2]) < float(g[1])) for g in named), out
    if p.returncode != 0 and (why := _out_of_attempts_by_machine_stalls(out)) is not None:
        pytest.skip(f"named right, then the machine's own stalls used up an iteration's attempts: {why}")
    assert p.returncode == 0, out
    sums = _summaries(tmp_path / "AILC.mcap")
    assert sorted({s.iteration for s in sums if not s.aborted}) == [0, 1, 2, 3]
    assert all("SCHED_FIFO" in s.timing.scheduling or "refused" in s.timing.scheduling for s in sums)


#: foreign frames a millisecond in the flood below: 40 a period, where the rig's own are 7. The
#: loopback bus filters them in software, so each costs the controller a receive and a decode;
#: this machine's realtime trials no longer hold their periods under it
FLOOD_PER_MS = 40


def _flood(spec: str, stop: threading.Event) -> None:
    """Frames of a COB-ID the rig does not use (0x123) on the bus of `spec`, until stopped."""
    from rig.drive.transport import LoopbackBus

    bus = LoopbackBus(channel=spec.removeprefix("loopback:"))
    burst = [can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)] * FLOOD_PER_MS
    try:
        while not stop.wait(0.001):
            bus.send_many(burst)
    finally:
        bus.shutdown()


@pytest.mark.alone
@pytest.mark.xdist_group("realtime_up")
def test_foreign_traffic_in_realtime_stops_trials_naming_it_and_none_is_learned(tmp_path, realtime_run):
    """Another device floods the bus from the first iteration on, until the run ends. Trials whose
    cycles it made late (over 5 % of them by more than 0.5 ms) are not learned from: each stops,
    retried and named as the foreign traffic's, and the run either stops naming it or completes
    with no trial that kept worse time than that (issue 24: a flooded trial was once learned
    from, with 10x the errors, and its faults blamed on the machine)."""
    realtime_run()
    args = [a for a in up_args(tmp_path, "AILC", _port()) if a != "-q"]
    spec = args[args.index("--can") + 1]
    p = start(*args, *SHORT, "--clock", "realtime")
    done = threading.Event()
    flood = threading.Thread(target=_flood, args=(spec, done), daemon=True)
    try:
        lines = _until_iteration_0(p)
        flood.start()
        rest, _ = p.communicate(timeout=120)
    finally:
        done.set()
        kill_left(p)
    flood.join(timeout=5)
    out = "".join(lines) + rest
    assert "Traceback" not in out, out
    # the flood began once iteration 0 was done: its tries may have met the machine's stalls
    retries = [x for x in out.splitlines() if x.startswith("  iteration ") and " -- " in x]
    retries = [x for x in retries if int(x.split()[1].rstrip(",")) > 0]
    assert all("foreign traffic on the bus" in x for x in retries), out
    if p.returncode != 0:
        assert p.returncode == 3, out
        stopped = [x for x in out.splitlines() if x.startswith("iteration ") and " aborted: " in x]
        assert stopped and "foreign traffic on the bus" in stopped[-1], out
        assert retries, out
    limit = int(2001 * ControllerOptions().max_late)
    for s in _summaries(tmp_path / "AILC.mcap"):  # the file reads, and nothing late was learned
        assert s.aborted or s.timing.late_cycles <= limit, (s.iteration, s.attempt, s.timing.late_cycles)


FOXGLOVE_TYPES = {"string", "number", "integer", "boolean", "object", "array"}


def foxglove_rule_breaches(schema, path="$"):
    """What Foxglove's and Lichtblick's JSON-schema parser would trip on: an object without
    properties, an array without one item schema, $ref/anyOf/oneOf/allOf, another type."""
    out = []
    if isinstance(schema, dict):
        for bad in ("$ref", "anyOf", "oneOf", "allOf"):
            if bad in schema:
                out.append(f"{path}: {bad}")
        t = schema.get("type")
        for one in t if isinstance(t, list) else [t]:
            if one is not None and one not in FOXGLOVE_TYPES:
                out.append(f"{path}: type {one}")
        if t == "object" and not isinstance(schema.get("properties"), dict):
            out.append(f"{path}: object without properties")
        if t == "array" and not isinstance(schema.get("items"), dict):
            out.append(f"{path}: array without one item schema")
        for k, v in (schema.get("properties") or {}).items():
            out += foxglove_rule_breaches(v, f"{path}.{k}")
        if isinstance(schema.get("items"), dict):
            out += foxglove_rule_breaches(schema["items"], f"{path}[]")
    return out


def check_against_schemas(path):
    """Every rig.* channel of a run's file by Foxglove's rules, and every message against
    its channel's schema by a real validator. Returns messages checked per topic."""
    import json

    import jsonschema

    checked = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        validators = {}
        for ch in summary.channels.values():
            sc = summary.schemas[ch.schema_id]
            assert sc.encoding == "jsonschema", ch.topic
            schema = json.loads(sc.data)
            if sc.name.startswith("rig."):  # foxglove.* are Foxglove's own, which it knows by name
                assert foxglove_rule_breaches(schema) == [], (ch.topic, foxglove_rule_breaches(schema))
            validators[ch.topic] = jsonschema.Draft202012Validator(schema)
        for _, ch, msg in reader.iter_messages():
            errors = list(validators[ch.topic].iter_errors(json.loads(msg.data)))
            assert not errors, (ch.topic, errors[0].message, errors[0].json_path)
            checked[ch.topic] = checked.get(ch.topic, 0) + 1
    return checked


def test_a_runs_frames_logged_by_python_can_read_back_and_decode_with_the_dbc(tmp_path):
    """python-can's own logger on the loopback bus during a short run, its LogReader reading
    the file back, and cantools decoding every frame with the DBC: none unknown."""
    import sys

    import can
    import cantools

    from tests.conftest import ROOT

    spec = loopback_spec()
    log = tmp_path / "bus.log"
    logger = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "can.logger",
            "-i",
            "rig_loopback",
            "-c",
            spec.removeprefix("loopback:"),
            "-f",
            str(log),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        # stopped by SIGINT, as at a terminal: a SIGINT ignored in this process (something in the
        # suite leaves it so) would be inherited, and Python then installs no KeyboardInterrupt
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        time.sleep(1.0)  # the logger's bus is open before the first frame
        args = up_args(tmp_path, "AILC", _port())
        args[args.index("--can") + 1] = spec
        # two trials of a quarter of the paper's: the bring-up's frames and the trials' kinds of frame
        p = start(*args, "--set", "iterations.last=1", "--set", "iterations.report=[1]", "--set", QUARTER)
        out, _ = p.communicate(timeout=300)
        assert p.returncode == 0, out
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            logger.communicate(timeout=30)
        finally:
            kill_left(logger)  # a logger that did not stop must not outlive the test
    db = cantools.database.load_file(str(ROOT / "schemas" / "rig_bus.dbc"))
    frames = list(can.LogReader(str(log)))
    samples = load(PAPER, [QUARTER]).samples
    assert len(frames) > 4 * samples  # a trial's SYNCs, TPDOs and RPDOs at least
    ids = set()
    for f in frames:
        db.decode_message(f.arbitration_id, bytes(f.data))  # raises on an unknown or malformed frame
        ids.add(f.arbitration_id)
    assert {0x000, 0x080, 0x181, 0x182, 0x281, 0x282, 0x201, 0x202, 0x601, 0x581, 0x701, 0x77F} <= ids


def _descendants(pid: int) -> list[int]:
    """Every process whose parent chain leads to pid (read from /proc)."""
    parents = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parents[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
    out, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parents.items() if pp == p]
        out += kids
        frontier += kids
    return out


def _alive(pids: list[int]) -> list[int]:
    left = []
    for p in pids:
        try:
            with open(f"/proc/{p}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] != "Z":
                    left.append(p)
        except OSError:
            pass
    return left


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGKILL])
def test_rig_up_owns_its_children_whatever_signal_it_gets(tmp_path, sig):
    """SIGTERM and SIGHUP: the orderly stop; SIGKILL: the children stop themselves (their
    parent-death signal is SIGTERM, the same orderly stop, all three at once). Either way nothing
    is left after the orderly stop's bound, and the file is whole."""
    p = start(*up_args(tmp_path, "AILC", _port()))
    path = tmp_path / "AILC.mcap"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 500_000):
        time.sleep(0.1)
    family = _descendants(p.pid)
    assert len(family) >= 3, family  # supervisor, emulator, controller (and their helpers)
    t0 = time.monotonic()
    os.kill(p.pid, sig)
    try:
        out, _ = p.communicate(timeout=30)
        deadline = time.monotonic() + 10
        while _alive(family) and time.monotonic() < deadline:
            time.sleep(0.05)
        gone_after = time.monotonic() - t0
        left = _alive(family)
    finally:
        kill_left(p)
        for q in _alive(family):
            os.kill(q, signal.SIGKILL)
    assert left == [], (left, out)
    # the launcher's STOP_WAIT (5 s) plus teardown: a bound on outliving, not a speed aim
    assert gone_after < 8.0, gone_after
    if sig != signal.SIGKILL:
        assert p.returncode == 128 + sig, out
        assert f"rig up: {signal.Signals(sig).name}: stopping" in out
    with open(path, "rb") as f:  # finished by the supervisor's orderly stop, in every case
        assert make_reader(f, validate_crcs=True).get_summary() is not None
    ctl_log = (tmp_path / "AILC.controller.log").read_text()
    assert "rig controller: stopped" in ctl_log, ctl_log[-2000:]


def test_a_child_that_dies_ends_rig_up_at_once_naming_it_and_its_log(tmp_path):
    """The controller killed mid-run: rig up ends within seconds, saying who and where its log
    is, not with a timeout of the supervisor's; the file is still finished."""
    p = start(*up_args(tmp_path, "AILC", _port()))
    path = tmp_path / "AILC.mcap"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (_size(path) or 0) < 500_000:
            if p.poll() is not None:  # ended on its own: what it said is the failure's cause
                pytest.fail(f"rig up ended with {p.returncode} before the kill:\n{p.communicate()[0]}")
            time.sleep(0.1)
        if (_size(path) or 0) < 500_000:
            p.kill()
            pytest.fail(f"the file had {_size(path)} bytes after 120 s; rig up said:\n{p.communicate()[0]}")
        os.kill(_child(p.pid, "controller"), signal.SIGKILL)
        t0 = time.monotonic()
        out, _ = p.communicate(timeout=60)
        took = time.monotonic() - t0
    finally:
        kill_left(p)
    assert p.returncode == 1, out
    assert took < 10, took
    assert "rig up: the controller exited with -9" in out and "AILC.controller.log" in out, out
    with open(path, "rb") as f:
        assert make_reader(f, validate_crcs=True).get_summary() is not None


def test_a_bus_that_cannot_be_opened_is_named_before_anything_starts(tmp_path):
    for spec, needle in (
        ("loopback:10.0.0.1:47000", "not a multicast address"),
        ("loopback:239.1.1.1:99999", "not 1..65535"),
        ("bogus", "unknown CAN transport"),
    ):
        args = up_args(tmp_path, "AILC", _port())
        args[args.index("--can") + 1] = spec
        p = start(*args)
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 1 and needle in out and "Traceback" not in out, out
        assert not (tmp_path / "AILC.mcap").exists()


@pytest.mark.parametrize("after", [1.5, 4.0])
def test_a_killed_supervisor_leaves_a_file_that_reads_back_to_about_a_second_before(tmp_path, after):
    """SIGKILL of the supervisor mid-run: its chunks are on disk up to its last flush (every
    iteration, and every second), and rig report reads them."""
    import threading

    args = [a for a in up_args(tmp_path, "AILC", _port()) if a != "-q"]
    p = start(*args)
    rows: list[tuple[float, int]] = []

    def read() -> None:
        for line in p.stdout:
            cols = line.split()
            if len(cols) >= 13 and cols[0].isdigit() and cols[1].isdigit():
                rows.append((time.monotonic(), int(cols[0])))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while not rows and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(after)
        killed_at = time.monotonic()
        os.kill(_child(p.pid, "supervisor"), signal.SIGKILL)
        p.wait(30)
        reader.join(10)
    finally:
        kill_left(p)
    assert p.returncode == 1
    data = report.read(tmp_path / "AILC.mcap")
    assert data.error is not None and data.error.startswith("unfinished"), data.error
    done_before = {i for t, i in rows if t < killed_at - 1.5}
    assert done_before and done_before <= set(data.summaries), (done_before, sorted(data.summaries))
    for i, s in data.summaries.items():  # every completed iteration the file has a summary of is whole
        assert s.aborted or len(data.samples[i]) == 2001, (i, len(data.samples[i]))
    results = report.iteration_results(data)
    assert {r.iteration for r in results} >= done_before


def test_a_full_disk_is_named_the_drives_stopped_and_what_was_written_reads_back(tmp_path):
    """The run folder on a 1 MiB tmpfs: the log fills during iteration 1."""
    full = tmp_path / "full"
    full.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(full)]).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        args = up_args(tmp_path, "AILC", _port())
        args[args.index("--out") + 1] = str(full / "run.mcap")
        p = start(*args)
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 1, out
        assert "No space left on device writing" in out and "the log holds iterations 0-" in out, out
        assert "Traceback" not in out, out
        data = report.read(full / "run.mcap")
        assert data.error.startswith("unfinished") and 0 in data.summaries
        assert len(data.samples[0]) == 2001
        ctl_log = (full / "run.controller.log").read_text()
        assert "abort" in ctl_log and "rig controller: stopped" in ctl_log, ctl_log
    finally:
        subprocess.run(["umount", str(full)])


def test_the_live_view_serves_the_runs_channels_to_a_foxglove_websocket_client(tmp_path):
    """rig up --live: a client speaking Foxglove's WebSocket protocol (written here from the
    protocol, not Foxglove's code; foxglove-sdk 0.30 names it foxglove.sdk.v1, the successor of
    foxglove.websocket.v1 with the same framing) sees the server, the channels with their
    schemas, and message data on /controller/sample and /tf, stamped with rig time; no more
    than the file holds."""
    import json
    import struct
    import threading

    from websockets.exceptions import ConnectionClosed, InvalidHandshake
    from websockets.sync.client import connect

    live_port = free_port()
    args = up_args(tmp_path, "AILC", _port())
    t_start = time.monotonic()
    # six trials of 6 s: the viewer must be subscribed while samples still flow, and the live
    # view comes up with the supervisor, about when the first trial starts (a 2 s trial's samples
    # were all sent before a starved client's subscription, at 9e0db88's local CI; three 4 s
    # trials before it under pytest -n 2 once lockstep ran at 5,000 cycles/s; six 4 s trials gave
    # a starved client none, at 7,000 cycles/s)
    p = start(
        *args,
        *("--set", "iterations.last=5", "--set", "iterations.report=[1]", "--set", "trial.duration=6"),
        *("--live", str(live_port)),
    )
    got: dict[str, list[tuple[int, bytes]]] = {"/controller/sample": [], "/tf": []}
    info, channels = {}, {}
    offered_first: set[str] = set()  # the topics offered when the first message came
    trace: list[str] = []

    def client() -> None:
        deadline = time.monotonic() + 60
        ws = None
        while ws is None and time.monotonic() < deadline:
            try:
                ws = connect(f"ws://127.0.0.1:{live_port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
            except (OSError, InvalidHandshake):  # not listening yet, or not ready to talk
                time.sleep(0.02)
        assert ws is not None, "the live view never listened"
        trace.append(f"connected {time.monotonic() - t_start:.2f}")
        subs = {}
        with ws:
            try:
                for frame in ws:
                    if isinstance(frame, str):
                        msg = json.loads(frame)
                        if msg["op"] == "serverInfo":
                            info.update(msg)
                        elif msg["op"] != "advertise":  # status, unadvertise: said if it fails
                            trace.append(f"{msg['op']} {str(msg)[:120]} {time.monotonic() - t_start:.2f}")
                        else:
                            for ch in msg["channels"]:
                                channels[ch["topic"]] = ch
                                if ch["topic"] in got:
                                    sid = len(subs) + 1
                                    subs[sid] = ch["topic"]
                                    trace.append(
                                        f"subscribe {ch['topic']} (channel {ch['id']}) {time.monotonic() - t_start:.2f}"
                                    )
                                    ws.send(
                                        json.dumps(
                                            {
                                                "op": "subscribe",
                                                "subscriptions": [{"id": sid, "channelId": ch["id"]}],
                                            }
                                        )
                                    )
                    elif frame[0] == 0x01:  # message data: subscription id, log time, payload
                        offered_first.update(() if offered_first else channels)
                        sid, stamp = struct.unpack_from("<IQ", frame, 1)
                        if not got[subs[sid]]:
                            trace.append(f"first {subs[sid]} {time.monotonic() - t_start:.2f}")
                        got[subs[sid]].append((stamp, frame[13:]))
            except ConnectionClosed:  # the server goes away at the end of the run
                pass

    errors: list[str] = []

    def guarded() -> None:
        try:
            client()
        except Exception as exc:  # noqa: BLE001 - said by the assertions below
            errors.append(repr(exc))

    t = threading.Thread(target=guarded, daemon=True)
    t.start()
    out, _ = p.communicate(timeout=300)
    t.join(30)
    assert p.returncode == 0, out
    assert info.get("name") == "rig" and "capabilities" in info, info
    from rig.channels import CHANNELS
    from rig.supervisor.mcap_log import OWN_TOPICS

    # every topic offered from the start: before the first message, whether or not it has had one
    assert {c.topic for c in CHANNELS} | set(OWN_TOPICS) <= offered_first, sorted(offered_first)
    sample = channels["/controller/sample"]
    assert sample["encoding"] == "json" and sample["schemaName"] == "rig.ControllerSample"
    assert json.loads(sample["schema"])["title"] == "rig.ControllerSample"
    with open(tmp_path / "AILC.mcap", "rb") as f:
        written = {ch.topic: 0 for ch in make_reader(f).get_summary().channels.values()}
        f.seek(0)
        for _, ch, _ in make_reader(f).iter_messages(topics=list(got)):
            written[ch.topic] += 1
    for topic, msgs in got.items():
        # a message, not a tuple: pytest shortens a tuple's items, and the trace says what happened
        assert 0 < len(msgs) <= written[topic], "\n".join(
            [f"{topic}: {len(msgs)} received, {written[topic]} written", *errors, *trace, out[-800:]]
        )
    s = msgspec.json.decode(got["/controller/sample"][-1][1], type=m.ControllerSample)
    assert got["/controller/sample"][-1][0] == round(s.rig_time * 1e9)  # the file's stamps: rig time
    print(
        f"live: {len(got['/controller/sample'])} of {written['/controller/sample']} samples, "
        f"{len(got['/tf'])} of {written['/tf']} /tf"
    )


@pytest.mark.skipif(bool(os.environ.get("VCANVM")), reason="1 kHz realtime is beyond software emulation")
@pytest.mark.alone
@pytest.mark.xdist_group("realtime_up")
def test_realtime_trials_start_where_lockstep_s_do(paper, realtime_run):
    """Each realtime trial's first sample is lockstep's, to the bit: the emulator's reset takes
    effect at the trial's first SYNC. The paper's start is exact (e(0) = 0 in `rig sim` without
    quantisation); the drives report it in encoder increments, so the first sample's e is that
    of the quantised start, which is lockstep's too (about 1.5 um, under an increment at the hand).
    A trial whose first TPDOs came late would hold the hold's last values there: the controller
    ends it before its first step and it is tried again, so every completed trial is checked.

    Only where the machine holds the rig's 1 kHz at all: a run that does not complete is a
    skip that says why (bench/bench_realtime.py measures realtime). The run is realtime_run,
    the stall test's undisturbed one."""
    path = realtime_run()
    twin = mirrored(paper, 3)
    first = simulate(twin, controllers(twin, ["AILC"])[0], keep_traces=True).traces[0][0]
    from rig.control.trace import Layout

    lay = Layout(2, 2)
    want = {name: tuple(float(v) for v in first[lay.columns(name)]) for name in ("q", "qd", "x", "e", "ed")}
    assert want["e"] != (0.0, 0.0) and max(map(abs, want["e"])) < 6e-6  # quantised, not zero
    data = report.read(path)
    assert data.error is None and sorted(data.summaries) == [0, 1, 2, 3]
    for i, summary in sorted(data.summaries.items()):
        assert not summary.aborted and summary.timing.missed_first == 0, summary.reason
        (s0,) = [s for s in data.samples[i] if s.k == 0]
        assert {name: tuple(getattr(s0, name)) for name in want} == want, i
