"""Hostile senders beside a running `rig up` (lockstep, three OS processes, loopback bus):
each either leaves the run unaffected, bit for bit, or ends it with a non-zero exit that
names the cause. Never exit 0 with different numbers."""

import json
import os
import threading
import time

import msgspec
import pytest
from mcap.reader import make_reader

from rig import messages as m
from rig.drive import nmt, pdo, sdo, sync
from rig.drive.transport import loopback_spec as rig_loopback
from rig.drive.transport import open_bus, to_message
from rig.vocabulary import FaultKind, Mode
from rig.zenoh_session import open_session
from tests.conftest import PAPER
from tests.procs import free_port, kill_left, loopback_spec, start
from tests.rig_helpers import OneProcessRig

#: one worker runs them all under pytest -n: the module's undisturbed run (or cluster) is made once
pytestmark = pytest.mark.xdist_group("hostile")

SHORT = ["--set", "iterations.last=3", "--set", "iterations.report=[1,3]"]
#: SHORT with trials of a quarter of the paper's (501 samples), where the claim is not about a
#: trial's length and nothing is timed against the run's end
QUICK = [*SHORT, "--set", "trial.duration=0.5"]
#: for an interference that ends the run: trials of a quarter of the paper's, and more of them
#: than the run will get through, so that after its first trial the run goes on at least as long
#: as SHORT's did (7,515 cycles to 6,003): only the first trial, which it waits for, is shorter
ENDED = ["--set", "iterations.last=15", "--set", "trial.duration=0.5"]
#: wait_for_trials' "a trial or so" in a run of ENDED's (or QUICK's) trials: the paper's first
#: 0.5 s trial leaves the file at about 170 kB (its 2 s one, about 590 kB)
QUICK_TRIAL_BYTES = 200_000


def _port():
    return free_port()


def up(tmp_path, name, can=None, port=None, rig_id=None, extra=(), short=SHORT):
    port = port or _port()
    args = [
        "up",
        "--scenario",
        str(PAPER),
        *short,
        "--can",
        can or loopback_spec(),
        "--zenoh-port",
        str(port),
        "--rig-id",
        rig_id or f"h{port}",
        "--out",
        str(tmp_path / f"{name}.mcap"),
        "-q",
        *extra,
    ]
    return start(*args), port


def summaries(path):
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        out = {}
        for _, _, msg in reader.iter_messages(topics=["/controller/iteration"]):
            s = msgspec.json.decode(msg.data, type=m.IterationSummary)
            out[s.iteration] = (s.aborted, s.max_e, s.rms_e, s.max_F, s.max_tau)
        return out


def wait_for_trials(path, p, bytes_=700_000, timeout=180):
    """Until the run's file says a trial or so is done (or the run ended)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and p.poll() is None:
        if path.exists() and path.stat().st_size > bytes_:
            return
        time.sleep(0.02)


def twin_summaries(short: list[str] = SHORT) -> dict[int, tuple]:
    """What an undisturbed lockstep run of SHORT (or these arguments like it) gives, as
    summaries() reads it: the offline twin's numbers, which such a run equals bit for bit
    (tests/test_up.py holds that, sample by sample), without the minute a rig up takes."""
    from rig.config import load
    from rig.offline.simulate import controllers, simulate
    from tests.rig_helpers import mirrored

    sets = [v for flag, v in zip(short[::2], short[1::2], strict=True) if flag == "--set"]
    scenario = load(PAPER, sets)
    twin = mirrored(scenario, scenario.iterations.last)
    result = simulate(twin, controllers(twin, ["AILC"])[0])
    return {it.iteration: (False, it.max_e, it.rms_e, it.max_F, it.max_tau) for it in result.iterations}


@pytest.fixture(scope="module")
def undisturbed():
    return twin_summaries()


def wait_to_see(session, rid, processes, timeout=60.0):
    """Until this new session has learnt of the processes (their liveliness tokens), so that its
    queries are routed to them."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        seen = {
            str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in session.liveliness().get(f"rig/{rid}/alive/*")
            if r.ok is not None
        }
        if seen >= set(processes):
            return
        time.sleep(0.05)
    raise AssertionError(f"the session never saw {processes}")


def sender(spec, frames, every, stop):
    """Frames onto the bus, again every `every` seconds (once if None), until stopped."""
    bus = open_bus(spec)
    try:
        while not stop.is_set():
            for f in frames:
                bus.send(to_message(f))
            if every is None:
                return
            time.sleep(every)
    finally:
        bus.shutdown()


HOSTILE_FRAMES = {
    "tpdos": (
        [pdo.encode_tpdo1(1, 0x27, 0, 0), pdo.encode_tpdo1(2, 0x27, 0, 0), pdo.encode_tpdo2(1, 0)],
        0.001,
        "TPDO 0x18",
    ),
    "sync": ([sync.encode(5)], None, "a SYNC it did not send (COB-ID 0x080)"),
    "sdo": (
        [sdo.download_request(1, 0x6072, 0, (1).to_bytes(2, "little"))],
        None,
        "an SDO request to node 1 from another client (0x601)",
    ),
    "rpdos": (
        [pdo.encode_rpdo1(1, 0x0F, 500)],
        0.001,
        "an RPDO for node 1 from another device (COB-ID 0x201)",
    ),
    "nmt": (
        [nmt.encode_command(nmt.NmtCommand.ENTER_PRE_OPERATIONAL, 1)],
        None,
        "an NMT command it did not send",
    ),
}


@pytest.mark.parametrize("case", list(HOSTILE_FRAMES))
def test_a_hostile_can_sender_ends_the_run_naming_the_cob_id(tmp_path, case):
    frames, every, named = HOSTILE_FRAMES[case]
    spec = loopback_spec()
    p, _ = up(tmp_path, case, can=spec, short=ENDED)
    stop = threading.Event()
    th = None
    try:
        wait_for_trials(tmp_path / f"{case}.mcap", p, QUICK_TRIAL_BYTES)
        assert p.poll() is None, p.communicate()[0]
        th = threading.Thread(target=sender, args=(spec, frames, every, stop), daemon=True)
        th.start()
        out, _ = p.communicate(timeout=60)
    finally:
        stop.set()
        kill_left(p)
        if th is not None:
            th.join(5)
    assert p.returncode != 0, out
    assert named in out, out
    assert "Traceback" not in out, out


def test_hostile_commands_are_refused_and_the_run_is_unaffected(tmp_path, undisturbed):
    """Without rig up's own Zenoh identity (with it, these peers could not even join:
    tests/test_hostile_zenoh.py), commands of peers that do not own the run are refused."""
    p, port = up(tmp_path, "owned", extra=("--zenoh-identity", "none"))
    hub = f"tcp/127.0.0.1:{port}"
    rid = f"h{port}"
    try:
        wait_for_trials(tmp_path / "owned.mcap", p)
        assert p.poll() is None, p.communicate()[0]
        session = open_session(connect=[hub])
        replies = []
        try:
            wait_to_see(session, rid, ("controller", "emulator"))
            for cmd in (
                m.Configure(duration=1e9),
                m.Configure(duration=2.0),  # the same trial: would wipe the learned memory
                m.StartIteration(
                    iteration=99, kp=(1e12, 1e12), kd=(0.0, 0.0), alpha=1.0, lp=(0.0, 0.0), ld=(0.0, 0.0)
                ),
                m.Abort(reason="hostile"),
            ):
                got = list(session.get(f"rig/{rid}/controller/cmd", payload=m.encode(cmd), timeout=5.0))
                replies.append(msgspec.json.decode(got[0].ok.payload.to_bytes(), type=m.ControllerReply))
            got = list(
                session.get(
                    f"rig/{rid}/emulator/cmd", payload=m.encode(m.SetScenario(payload=50.0)), timeout=5.0
                )
            )
            replies.append(msgspec.json.decode(got[0].ok.payload.to_bytes(), type=m.EmulatorReply))
            # a status is anyone's to read
            got = list(session.get(f"rig/{rid}/controller/cmd", payload=m.encode(m.GetStatus()), timeout=5.0))
            status = msgspec.json.decode(got[0].ok.payload.to_bytes(), type=m.ControllerReply)
        finally:
            session.close()
        second = start(
            "supervisor",
            "--scenario",
            str(PAPER),
            *SHORT,
            "--rig-id",
            rid,
            "--zenoh-connect",
            hub,
            "--zenoh-listen",
            "tcp/127.0.0.1:0",
            "--out",
            str(tmp_path / "second.mcap"),
        )
        second_out, _ = second.communicate(timeout=60)
        out, _ = p.communicate(timeout=300)
    finally:
        kill_left(p)
    for r in replies:
        assert not r.ok and r.error is not None and r.error.startswith("busy: owned by supervisor"), r
    assert status.ok
    assert second.returncode == 1, second_out
    assert "busy: owned by supervisor" in second_out and "Traceback" not in second_out, second_out
    assert not (tmp_path / "second.mcap").exists()
    assert p.returncode == 0, out
    assert summaries(tmp_path / "owned.mcap") == undisturbed


#: SHORT with more trials: a first run that is still going while a second rig up starts and
#: listens (a few seconds on a loaded machine; SHORT's last trials took less in lockstep at
#: ~5,000 cycles/s, and the second then found the bus free)
LONGER = ["--set", "iterations.last=8", "--set", "iterations.report=[1,3]"]


def test_a_second_rig_on_the_same_bus_refuses_and_the_first_is_unaffected(tmp_path):
    spec = loopback_spec()
    first, _ = up(tmp_path, "first", can=spec, short=LONGER)
    try:
        wait_for_trials(tmp_path / "first.mcap", first)
        assert first.poll() is None, first.communicate()[0]
        second, _ = up(tmp_path, "second", can=spec)
        second_out, _ = second.communicate(timeout=60)
        out, _ = first.communicate(timeout=300)
    finally:
        kill_left(first)
    assert second.returncode == 1, second_out
    assert (
        "another CANopen master is active on" in second_out
        or "drives with node ids 1, 2 already answer on" in second_out
    ), second_out
    assert "Traceback" not in second_out, second_out
    assert first.returncode == 0, out
    assert summaries(tmp_path / "first.mcap") == twin_summaries(LONGER)


def test_two_rig_ids_keep_apart_on_the_loopback_bus_by_default(tmp_path):
    """Two rigs at once, each on the loopback bus its rig id picks: both complete, each with the
    undisturbed numbers (QUICK's: the two runs overlap from their bring-ups on, whatever the
    trials' length)."""
    ids = [f"a{os.getpid()}", f"b{os.getpid()}"]
    while rig_loopback(ids[0]) == rig_loopback(ids[1]):
        ids[1] += "x"
    undisturbed = twin_summaries(QUICK)
    runs = [up(tmp_path, rid, can="loopback", rig_id=rid, short=QUICK)[0] for rid in ids]
    try:
        outs = [p.communicate(timeout=180)[0] for p in runs]
    finally:
        kill_left(*runs)
    for p, out, rid in zip(runs, outs, ids, strict=True):
        assert p.returncode == 0, out
        said = next(line for line in out.splitlines() if line.startswith("rig up: CAN "))
        assert rig_loopback(rid).removeprefix("loopback") in said
        assert summaries(tmp_path / f"{rid}.mcap") == undisturbed


def test_a_controller_refuses_a_bus_with_another_master_naming_what_it_heard(tmp_path):
    spec = loopback_spec()
    stop = threading.Event()
    master = [sync.encode(1), nmt.encode_heartbeat(127, nmt.NmtState.OPERATIONAL)]
    th = threading.Thread(target=sender, args=(spec, master, 0.01, stop), daemon=True)
    th.start()
    try:
        p = start("controller", "--scenario", str(PAPER), "--can", spec, "--no-zenoh")
        out, _ = p.communicate(timeout=30)
    finally:
        stop.set()
        th.join(5)
    assert p.returncode == 1, out
    assert (
        f"another CANopen master is active on rig_loopback:{spec.removeprefix('loopback:')}: SYNC and "
        "heartbeat 0x77F" in out
    ), out
    assert "Traceback" not in out


def test_the_loopback_ports_follow_the_rig_id():
    assert rig_loopback("rig") == rig_loopback("rig")
    ports = {json.dumps(rig_loopback(f"r{i}")) for i in range(20)}
    assert len(ports) >= 18  # a port per id, bar the odd collision


def test_an_unowned_controller_bounds_every_command(paper):
    rig = OneProcessRig(paper)
    try:
        c = rig.controller
        for cmd, field in (
            (m.Configure(duration=1e9), "duration"),
            (
                m.StartIteration(
                    iteration=1, kp=(1e12, 1.0), kd=(1.0, 1.0), alpha=0.5, lp=(1.0, 1.0), ld=(1.0, 1.0)
                ),
                "kp",
            ),
            (m.MoveTo(q=(float("inf"), 0.0)), "q must be finite"),
        ):
            reply = c.command(m.encode(cmd) if not isinstance(cmd, m.MoveTo) else cmd)
            assert not reply.ok and field in (reply.error or ""), reply
        assert c.core is not None and c.core.mode.value == "hold"
    finally:
        rig.close()


def test_a_drive_setting_changed_between_trials_stops_the_drives_naming_it(paper):
    rig = OneProcessRig(
        msgspec.structs.replace(paper, trial=msgspec.structs.replace(paper.trial, duration=0.2))
    )
    try:
        rig.run_iteration("AILC", 1)
        rig.emulator.core.drives[0].od[0x6072] = 10  # behind the rig's back: no frame on the bus
        with pytest.raises(
            AssertionError, match=r"node 1: 0x6072:0 \(max torque\) reads 10, was 32767 at bring-up"
        ):
            rig.run_iteration("AILC", 2)
        assert rig.controller.core.mode == Mode.STOPPED and rig.controller.core.fault == FaultKind.BUS
    finally:
        rig.close()
