"""Hostile and careless peers on a running rig's Zenoh network, a live viewer that stops reading,
two runs in one folder (issue 24's table, row by row): each leaves the run identical to an
undisturbed one, or ends it with a non-zero exit and a line naming the cause. Never exit 0 with
other numbers, never a traceback, never a hang; the file always reads (checked by the mcap
package's own reader, CRCs included). Lockstep `rig up`, three OS processes, 127.0.0.1 only."""

from __future__ import annotations

import contextlib
import json
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest
import zenoh
from mcap.reader import make_reader

from rig import messages as m
from rig.runtime.ownership import client_from
from rig.zenoh_session import open_session
from tests.conftest import PAPER
from tests.procs import ROOT, free_port, kill_left, loopback_spec, start
from tests.test_hostile import ENDED, SHORT, summaries, twin_summaries, wait_for_trials, wait_to_see

#: one worker runs them all under pytest -n: the module's undisturbed run (or cluster) is made once
pytestmark = pytest.mark.xdist_group("hostile_zenoh")

OPEN = ["--zenoh-identity", "none"]
#: the drives' heartbeat watchdog stretched: this machine is shared, and a lockstep run's numbers
#: do not depend on it (a run that a loaded host stops is tried again; one that runs out of tries
#: would fail a comparison for a reason that is not the one under test)
PATIENT = ["--watchdog-scale", "5"]


def _port() -> int:
    return free_port()


def up(
    tmp_path: Path, name: str, *extra: str, short: list[str] = SHORT
) -> tuple[subprocess.Popen[str], int, str]:
    port = _port()
    rid = f"z{port}"
    p = start(
        "up",
        "--scenario",
        str(PAPER),
        *short,
        "--can",
        loopback_spec(),
        "--zenoh-port",
        str(port),
        "--rig-id",
        rid,
        "--out",
        str(tmp_path / f"{name}.mcap"),
        "-q",
        *PATIENT,
        *extra,
    )
    return p, port, rid


def finish(p: subprocess.Popen[str], timeout: float = 180) -> str:
    try:
        out, _ = p.communicate(timeout=timeout)
    finally:
        kill_left(p)
    assert "Traceback" not in out, out
    return out


def metadata(path: Path) -> dict[str, dict[str, str]]:
    """The run file's metadata, read with CRCs checked (the file reads)."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None
        return {md.name: dict(md.metadata) for md in reader.iter_metadata()}


@pytest.fixture(scope="module")
def undisturbed():
    """The reference: an undisturbed run's numbers (they do not depend on the Zenoh identity)."""
    return twin_summaries()


def wait_for_trial(session: zenoh.Session, rid: str, iteration: int, timeout: float = 240.0) -> None:
    """Until the rig publishes samples of `iteration` (seen by this session)."""
    seen: queue.SimpleQueue[int] = queue.SimpleQueue()
    sub = session.declare_subscriber(
        f"rig/{rid}/controller/sample", lambda s: seen.put(json.loads(s.payload.to_bytes())["iteration"])
    )
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            try:
                if seen.get(timeout=0.5) >= iteration:
                    return
            except queue.Empty:
                continue
        raise AssertionError(f"iteration {iteration} never started")
    finally:
        sub.undeclare()


TIMING = m.TimingStats(2001, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0, "none")
Z = (0.0, 0.0)


def forged_summary(iteration: int) -> bytes:
    return m.encode(
        m.IterationSummary(
            iteration=iteration,
            attempt=0,
            samples=2001,
            aborted=False,
            fault="",
            fault_ns=0,
            kp=(60.0, 60.0),
            kd=(60.0, 60.0),
            max_e=(0.0001, 0.0001),
            rms_e=(0.0001, 0.0001),
            max_F=(1.0, 1.0),
            max_tau=(1.0, 1.0),
            rig_time=9.0,
            clock="lockstep",
            timing=TIMING,
        )
    )


def forged_sample(seq: int, iteration: int, k: int) -> bytes:
    return m.encode(
        m.ControllerSample(
            seq=seq,
            rig_time=9.0 + k * 1e-3,
            iteration=iteration,
            attempt=0,
            k=k,
            t=k * 1e-3,
            q=Z,
            qd=Z,
            x=Z,
            xd=Z,
            e=(0.5, 0.5),
            ed=Z,
            F=Z,
            tau=Z,
            H=Z,
        )
    )


MARK = "an event put by another peer"
#: the issue's malformed puts (row 1, 2) and well-formed forgeries of a peer that is not the rig's
#: (rows 3, 4): (key suffix, payload)
CARELESS = [
    ("controller/sample", b"not json"),
    ("controller/iteration", b"not json"),
    ("controller/event", b"[1, 2]"),
    ("emulator/status", b'{"rig_time": 1e300}'),
    ("emulator/truth", b'{"rig_time": 1e12}'),
    ("controller/iteration", forged_summary(2)),
    *[("controller/sample", forged_sample(10**6 + k, 2, k)) for k in range(50)],
    ("controller/event", m.encode(m.ControllerEvent(rig_time=9.0, level="error", text=MARK))),
]


def put_all(session: zenoh.Session, rid: str, puts: list[tuple[str, bytes]]) -> None:
    for suffix, payload in puts:
        session.put(f"rig/{rid}/{suffix}", payload)


def test_a_peer_without_the_runs_identity_gets_nothing(tmp_path, undisturbed):
    """rig up's default: per-run credentials and the supervisor's access control. A peer without them
    puts every malformed and forged message of the issue, holds tokens on the supervisor's key,
    serves the controller's commands and sends one: nothing lands in the file, no query reaches
    it or is answered, no token is seen, and the run's numbers are the undisturbed ones."""
    p, port, rid = up(tmp_path, "run")
    hub = f"tcp/127.0.0.1:{port}"
    queries: list[object] = []
    try:
        wait_for_trials(tmp_path / "run.mcap", p)
        assert p.poll() is None, p.communicate()[0]
        intruder = open_session(connect=[hub])
        try:
            seen = list(intruder.liveliness().get(f"rig/{rid}/alive/**", timeout=2.0))  # before its own
            tokens = [
                intruder.liveliness().declare_token(f"rig/{rid}/alive/supervisor"),
                intruder.liveliness().declare_token(f"rig/{rid}/alive/controller"),
            ]
            # what reaches it of the supervisor's queries (its own query, below, reaches it too)
            rogue = intruder.declare_queryable(
                f"rig/{rid}/controller/cmd", lambda q: queries.append(q.attachment) if q.attachment else None
            )
            for _ in range(3):
                put_all(intruder, rid, CARELESS)
                time.sleep(0.2)
            replies = list(
                intruder.get(f"rig/{rid}/controller/cmd", payload=m.encode(m.ResetMemory()), timeout=2.0)
            )
            peers = list(intruder.info.peers_zid())
            rogue.undeclare()
            for t in tokens:
                t.undeclare()
        finally:
            intruder.close()
        out = finish(p)
    finally:
        kill_left(p)
    assert peers == [] and [r for r in replies if r.ok is not None] == [] and queries == []
    assert [str(r.ok.key_expr) for r in seen if r.ok is not None] == []
    assert p.returncode == 0, out
    assert "foreign" not in out, out
    assert "foreign messages" not in metadata(tmp_path / "run.mcap")
    assert summaries(tmp_path / "run.mcap") == undisturbed


def test_malformed_and_forged_puts_of_another_peer_are_foreign(tmp_path, undisturbed):
    """Without the run's identity (--zenoh-identity none): the issue's malformed payloads (the
    supervisor used to die on each) and forged summaries, samples and events put by a peer that
    is not the rig's publisher. Each is named and counted as foreign, none is in the file, and
    the run is the undisturbed one."""
    p, port, rid = up(tmp_path, "run", *OPEN)
    try:
        peer = open_session(connect=[f"tcp/127.0.0.1:{port}"])
        try:
            wait_to_see(peer, rid, ("controller", "emulator"))
            wait_for_trial(peer, rid, 1)
            for _ in range(3):
                put_all(peer, rid, CARELESS)
                time.sleep(0.3)
        finally:
            peer.close()
        out = finish(p)
    finally:
        kill_left(p)
    assert p.returncode == 0, out
    assert "foreign messages, not the run's:" in out and "no source information" in out, out
    md = metadata(tmp_path / "run.mcap")
    assert "foreign messages" in md
    with open(tmp_path / "run.mcap", "rb") as f:  # none of the forgeries is in the file
        for _, ch, msg in make_reader(f).iter_messages(topics=["/controller/sample", "/controller/event"]):
            if ch.topic == "/controller/sample":
                assert msgspec.json.decode(msg.data, type=m.ControllerSample).seq < 10**6
            else:
                assert MARK not in msg.data.decode(), msg.data
    assert summaries(tmp_path / "run.mcap") == undisturbed


def test_a_forger_that_copies_the_source_information_stops_the_run(tmp_path):
    """A deliberate forger reads the controller's source information off its summaries and puts a
    summary with max|e| 0.0001 under it while a trial runs (the first from iteration 2 on whose
    samples it sees, having a summary's source): the run stops, naming the summary that disagrees
    with its samples (or the source that does not run on). ENDED's trials: the run stops there,
    and a run that did not would go on, and exit 0."""
    p, port, rid = up(tmp_path, "run", *OPEN, short=ENDED)
    done = threading.Event()
    forged: list[int] = []
    try:
        forger = open_session(connect=[f"tcp/127.0.0.1:{port}"])
        source: dict[str, object] = {}

        def on_summary(s: zenoh.Sample) -> None:
            if s.source_info is not None:
                source["summary"] = s.source_info

        def on_sample(s: zenoh.Sample) -> None:
            body = json.loads(s.payload.to_bytes())
            si = source.get("summary")
            # at a trial's first sample seen, a trial before the real summary: put near its end
            # (10 samples, then 200), the real one came first at a faster lockstep (the forged
            # one a repeat, rc 0: a clean clone's CI at a7f93c4); only at iteration 2 itself, a
            # loaded CI's forger subscribed after it (done never set, at afd8a90)
            if body["iteration"] >= 2 and si is not None and not done.is_set():
                done.set()
                forged.append(body["iteration"])
                copied = zenoh.SourceInfo(si.source_id, si.source_sn + 1)  # type: ignore[attr-defined]
                forger.put(
                    f"rig/{rid}/controller/iteration", forged_summary(body["iteration"]), source_info=copied
                )

        subs = [
            forger.declare_subscriber(f"rig/{rid}/controller/iteration", on_summary),
            forger.declare_subscriber(f"rig/{rid}/controller/sample", on_sample),
        ]
        try:
            out = finish(p)
        finally:
            for s in subs:
                s.undeclare()
            forger.close()
    finally:
        kill_left(p)
    assert done.is_set(), out
    assert p.returncode != 0, out
    assert (
        f"the summary of iteration {forged[0]} (attempt 1) disagrees with its samples" in out
        or "controller/iteration: the controller's messages do not run on" in out
    ), out
    metadata(tmp_path / "run.mcap")


def test_a_command_under_a_copied_token_stops_the_run(tmp_path):
    """Without the run's identity, a rogue queryable on the controller's key sees the supervisor's
    queries and copies the run token, then sends reset_memory under it (the issue: accepted, rc 0,
    iteration 2's max|e2| 0.2655 against 0.0354). The controller counts the commands it took from
    its owner in every reply: the supervisor sees one it did not send and stops, naming it.
    ENDED's trials: the run stops there."""
    p, port, rid = up(tmp_path, "run", *OPEN, short=ENDED)
    copied: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    try:
        rogue = open_session(connect=[f"tcp/127.0.0.1:{port}"])
        try:
            q = rogue.declare_queryable(
                f"rig/{rid}/controller/cmd",
                lambda q: copied.put(q.attachment.to_bytes()) if q.attachment else None,
            )
            token = None
            deadline = time.monotonic() + 90
            while token is None and time.monotonic() < deadline:
                with contextlib.suppress(queue.Empty):
                    a = copied.get(timeout=0.5)
                    token = a if client_from(a) is not None else None
            assert token is not None, "the rogue never saw a supervisor's query"
            wait_for_trial(rogue, rid, 2)
            replies = list(
                rogue.get(
                    f"rig/{rid}/controller/cmd",
                    payload=m.encode(m.ResetMemory()),
                    attachment=token,
                    timeout=5.0,
                )
            )
            q.undeclare()
        finally:
            rogue.close()
        out = finish(p)
    finally:
        kill_left(p)
    got = [
        msgspec.json.decode(r.ok.payload.to_bytes(), type=m.ControllerReply)
        for r in replies
        if r.ok is not None
    ]
    # taken under the copied token (not refused as another owner's): what the supervisor must see
    assert got and all(g.owner is None for g in got), (got, out)
    assert p.returncode != 0, out
    assert "another peer has a copy of the token" in out, out
    metadata(tmp_path / "run.mcap")


def test_the_controller_notices_its_supervisor_gone_whatever_tokens_others_hold(tmp_path):
    """A rogue peer holds liveliness tokens on the shared supervisor key and on the real
    supervisor's own key (copied off the network); the supervisor is then SIGKILLed mid-trial.
    The controller watches its owner's own token and its owner's session: it quick-stops.
    ENDED's trials: the run ends there."""
    port = _port()
    spec, hub, rid = loopback_spec(), f"tcp/127.0.0.1:{port}", f"k{port}"
    common = ["--scenario", str(PAPER), *ENDED]
    sup = start(
        "supervisor",
        *common,
        "--rig-id",
        rid,
        "--zenoh-listen",
        hub,
        "--out",
        str(tmp_path / "run.mcap"),
        "--emulator",
        "yes",
    )
    emu = start("emulator", *common, "--can", spec, "--rig-id", rid, "--zenoh-connect", hub)
    ctl = start("controller", *common, "--can", spec, "--rig-id", rid, "--zenoh-connect", hub)
    try:
        rogue = open_session(connect=[hub])
        try:
            keys: queue.SimpleQueue[str] = queue.SimpleQueue()
            watch = rogue.liveliness().declare_subscriber(
                f"rig/{rid}/alive/supervisor/**", lambda s: keys.put(str(s.key_expr)), history=True
            )
            tokens = [rogue.liveliness().declare_token(f"rig/{rid}/alive/supervisor")]
            own = keys.get(timeout=90)
            tokens.append(rogue.liveliness().declare_token(own))  # a copy of the real supervisor's own
            wait_for_trial(rogue, rid, 1)
            sup.send_signal(signal.SIGKILL)
            sup.wait(10)
            lost = ""
            deadline = time.monotonic() + 20
            lines: queue.SimpleQueue[str] = queue.SimpleQueue()
            threading.Thread(target=lambda: [lines.put(x) for x in ctl.stdout], daemon=True).start()  # type: ignore[union-attr]
            while "supervisor lost: quick stop" not in lost and time.monotonic() < deadline:
                with contextlib.suppress(queue.Empty):
                    lost += lines.get(timeout=0.5)
            watch.undeclare()
            for t in tokens:
                t.undeclare()
        finally:
            rogue.close()
    finally:
        for proc in (ctl, emu):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in (ctl, emu):
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
        kill_left(sup, emu, ctl)
    assert "supervisor lost: quick stop" in lost, lost
    assert "Traceback" not in lost


def test_a_viewer_that_never_reads_does_not_hold_the_run_up(tmp_path, undisturbed):
    """A Foxglove WebSocket client subscribes to every channel and then never reads (nor closes):
    rig up ends by itself (a hang fails the bounded wait), the tables printed; the file and the
    numbers are the undisturbed ones. (Whether the SDK's stop blocks on this viewer depends on how
    full its socket is when the run ends: test_closing_the_live_view_is_bounded makes sure it is.)"""
    live = free_port()
    p, _, _ = up(tmp_path, "run", *OPEN, "--live", str(live))
    viewer = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "stuck_viewer.py"), str(live), "300"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert viewer.stdout is not None and viewer.stdout.readline().startswith("subscribed"), "no viewer"
        out = finish(p, timeout=240)
        still_reading = viewer.poll() is None  # it never let go: the run ended without it
    finally:
        kill_left(p, viewer)
    assert p.returncode == 0, out
    assert still_reading
    assert "Table 1" in out and "retries:" in out, out
    assert summaries(tmp_path / "run.mcap") == undisturbed


def test_closing_the_live_view_is_bounded_and_names_a_viewer_left_behind(tmp_path):
    """The live view with a viewer that subscribed to everything and never reads, after more than
    its socket and the SDK's backlog hold: the SDK's own stop waits for that viewer (measured: for
    good); Live.close returns all the same, and names the viewer exactly when it left one behind."""
    from rig.supervisor.live import Live

    port = free_port()
    live = Live("127.0.0.1", port)
    for topic in ("/a", "/b"):
        live.advertise(topic, "x", b"{}")
    viewer = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "stuck_viewer.py"), str(port), "120"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert viewer.stdout is not None and viewer.stdout.readline().startswith("subscribed"), "no viewer"
        payload = b'{"x": "' + b"y" * 400 + b'"}'
        for i in range(200_000):  # ~80 MB: far beyond what the sockets and the backlog hold
            live.write("/a", "x", b"{}", i * 1000, payload)
        left: list[str | None] = []
        closing = threading.Thread(target=lambda: left.append(live.close()), daemon=True)
        closing.start()
        closing.join(30)  # a bound on a hang, not a measured figure
        assert not closing.is_alive(), "Live.close did not return"
        behind = any(t.name == "live-view-stop" and t.is_alive() for t in threading.enumerate())
        assert (left[0] is not None) == behind, (left, behind)
        assert left[0] is None or ("left behind" in left[0] and "1 subscribed" in left[0]), left
    finally:
        kill_left(viewer)


def test_two_rig_ups_in_one_folder_in_one_second_take_their_own_files(tmp_path):
    """Two `rig up` at once in one folder with default names (of the same second, most often), on
    one bus (the second, or both, refused: each hears the other's bring-up; how the refusal is
    named is tests/test_hostile.py's): each writes only files of its own, every file reads, and
    a completed run's file is whole."""
    spec = loopback_spec()
    args = [
        sys.executable,
        "-m",
        "rig.cli",
        "up",
        "--scenario",
        str(PAPER),
        "--set",
        "iterations.last=1",
        "--set",
        "iterations.report=[1]",
        "--set",
        "trial.duration=0.5",  # a quarter of the paper's: what is claimed is the files, from the start
        "--can",
        spec,
        "-q",
    ]
    procs = []
    for _ in range(2):
        procs.append(
            subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        )
        time.sleep(0.3)  # the first takes the bus; the second comes in its bring-up
    outs = [finish(pr) for pr in procs]
    files = sorted((tmp_path / "runs").iterdir())
    mcaps = [f for f in files if f.suffix == ".mcap"]
    assert len(mcaps) == 2 and len({f.name for f in mcaps}) == 2, files
    assert len([f for f in files if f.name.endswith(".log")]) == 4, files
    for f in mcaps:
        metadata(f)
    for pr, out in zip(procs, outs, strict=True):
        if pr.returncode == 0:
            (path,) = [f for f in mcaps if f.name in out]
            assert len(summaries(path)) == 2, out


def test_a_viewer_that_connects_mid_run_gets_the_one_shot_topics():
    """The arm's geometry is written once, at the start; a viewer that subscribes later gets it
    too, sent again at the next message the live view writes."""
    import struct

    from websockets.sync.client import connect

    from rig.supervisor.live import Live
    from rig.supervisor.mcap_log import ONE_SHOT_TOPICS

    port = free_port()
    live = Live("127.0.0.1", port, latched=ONE_SHOT_TOPICS)
    try:
        live.write("/arm/geometry", "g", b"{}", 0, b'{"the": "geometry"}')  # before anyone is there
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5) as ws:
            channel = None
            while channel is None:
                msg = json.loads(ws.recv(timeout=5))
                if msg["op"] == "advertise":
                    channel = next((c["id"] for c in msg["channels"] if c["topic"] == "/arm/geometry"), None)
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel}]}))
            got = None
            deadline = time.monotonic() + 10
            while got is None and time.monotonic() < deadline:
                live.write("/tf", "t", b"{}", 1000, b"{}")  # the run goes on
                with contextlib.suppress(TimeoutError):
                    frame = ws.recv(timeout=0.2)
                    if (
                        isinstance(frame, bytes)
                        and frame[0] == 0x01
                        and struct.unpack_from("<I", frame, 1)[0] == 7
                    ):
                        got = frame[13:]
        assert got == b'{"the": "geometry"}'
    finally:
        live.close()
