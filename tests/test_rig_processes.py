"""Controller and emulator as separate OS processes over the loopback transport, driven over Zenoh."""

import signal
import time

import msgspec
import pytest
import zenoh
from msgspec.structs import replace

from rig import messages as m
from rig.offline.simulate import controllers, initial_state, simulate
from rig.zenoh_session import Keys, open_session
from tests.procs import REALTIME, SLOW, start, stop
from tests.rig_helpers import mirrored


def ask(session, key, cmd, kind):
    for r in session.get(key, payload=m.encode(cmd), timeout=30.0 * SLOW):
        assert r.ok is not None, r.err.payload.to_string()
        reply = msgspec.json.decode(r.ok.payload.to_bytes(), type=kind)
        assert reply.ok, reply.error
        return reply
    raise AssertionError(f"no reply on {key}")


def wait_alive(session, keys, names, timeout=90.0 * SLOW):
    sub = session.liveliness().declare_subscriber(
        keys.alive_all, zenoh.handlers.FifoChannel(16), history=True
    )
    seen, deadline = set(), time.monotonic() + timeout
    while seen != set(names) and time.monotonic() < deadline:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.05)
        elif s.kind == zenoh.SampleKind.PUT:
            seen.add(str(s.key_expr).rsplit("/", 1)[-1])
    sub.undeclare()
    return seen


@pytest.mark.parametrize("clock", ["lockstep", REALTIME])
@pytest.mark.can
def test_controller_and_emulator_processes_run_trials(paper, clock, can_spec):
    """Without a supervisor, so without its recovery: realtime runs with windows wide enough
    for this machine's stalls (up to ~40 ms seen), to test the path, not the machine."""
    spec = can_spec
    port = 40000 + (time.monotonic_ns() // 1000) % 9000
    hub = f"tcp/127.0.0.1:{port}"
    keys = Keys(f"t{port}")
    common = ["--can", spec, "--rig-id", keys.rig_id, "--clock", clock]
    lenient = ["--set", "drives.sync_loss_periods=100"] if clock == "realtime" else []
    emu = start("emulator", *common, "--zenoh-listen", hub, *lenient)
    # realtime on a loaded 2-core VM stalls now and then: test the path, not the 5-cycle strictness
    tolerant = ["--max-missing", "50"] if clock == "realtime" else []
    ctl = start("controller", *common, "--zenoh-connect", hub, "--watchdog-scale", str(SLOW), *tolerant)
    session = open_session(connect=[hub])
    try:
        assert wait_alive(session, keys, {"emulator", "controller"}) == {"emulator", "controller"}
        sums = session.declare_subscriber(keys.controller_iteration, zenoh.handlers.FifoChannel(8))
        # lockstep: a 1 s trial (half the paper's) keeps the comparison exact and the VM's run
        # short; realtime keeps the paper's 2 s, where the few hold cycles between the reset
        # and the start (the arm starts moving, and the hold brakes it) weigh less
        duration = 1.0 if clock == "lockstep" else paper.trial.duration
        twin = mirrored(replace(paper, trial=replace(paper.trial, duration=duration)), 1)
        ask(session, keys.controller_cmd, m.Configure(duration=twin.trial.duration), m.ControllerReply)
        rc = controllers(twin, ["AILC"])[0]
        ref = simulate(twin, rc)
        q = [float(x) for x in initial_state(twin)]
        got = []
        for i in (0, 1):
            ask(session, keys.emulator_cmd, m.Reset(q=(q[0], q[1]), qd=(q[2], q[3])), m.EmulatorReply)
            kp, kd = rc.gains(i, twin.gains)
            alpha, lp, ld = rc.learning_gains(i, twin.gains)
            ask(session, keys.controller_cmd,
                m.StartIteration(iteration=i, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld), m.ControllerReply)  # fmt: skip
            sample = sums.recv()
            got.append(msgspec.json.decode(sample.payload.to_bytes(), type=m.IterationSummary))
        for s in got:
            assert not s.aborted, s.reason
            assert s.samples == twin.samples
        if clock == "lockstep":  # deterministic: equals the offline twin
            for s in got:
                assert s.max_e == pytest.approx(ref.at(s.iteration).max_e, abs=1e-6)
        else:  # the wall clock decides the timing: close, not equal
            for s in got:
                assert s.max_e[0] == pytest.approx(ref.at(s.iteration).max_e[0], rel=0.3)
            assert "SCHED_FIFO" in got[-1].timing.scheduling or "refused" in got[-1].timing.scheduling
        sums.undeclare()
    finally:
        session.close()
        results = [stop(p, signal.SIGINT) for p in (ctl, emu)]
        print("controller:", results[0][1], "\nemulator:", results[1][1])
    for code, out in results:
        assert code == 0, out
    assert "rig controller: stopped" in results[0][1]
