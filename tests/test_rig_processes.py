"""Controller and emulator as separate OS processes over the loopback transport, driven over Zenoh."""

import signal
import time

import msgspec
import pytest
import zenoh
from msgspec.structs import replace

from rig import messages as m
from rig.channels import CONTROLLER_ITERATION
from rig.offline.simulate import controllers, initial_state, simulate
from rig.zenoh_session import Keys, open_session
from tests.procs import SLOW, free_port, start, stop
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


@pytest.mark.can
def test_controller_and_emulator_processes_run_trials(paper, can_spec):
    """Driven by hand, without a supervisor: lockstep only. In realtime this sequence (a reset
    under the hold, no recovery) failed 4 of 5 times on a machine that stalls over 50 ms; the
    realtime path is tested through rig up, whose supervisor moves before it resets and
    recovers from faults (test_up.py)."""
    spec = can_spec
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    keys = Keys(f"t{port}")
    common = ["--can", spec, "--rig-id", keys.rig_id, "--clock", "lockstep"]
    emu = start("emulator", *common, "--zenoh-listen", hub)
    ctl = start("controller", *common, "--zenoh-connect", hub, "--watchdog-scale", str(SLOW))
    session = open_session(connect=[hub])
    try:
        assert wait_alive(session, keys, {"emulator", "controller"}) == {"emulator", "controller"}
        sums = session.declare_subscriber(keys.of(CONTROLLER_ITERATION), zenoh.handlers.FifoChannel(8))
        # a 1 s trial (half the paper's) keeps the VM's run short
        twin = mirrored(replace(paper, trial=replace(paper.trial, duration=1.0)), 1)
        ask(session, keys.controller_cmd, m.Configure(duration=twin.trial.duration), m.ControllerReply)
        rc = controllers(twin, ["AILC"])[0]
        ref = simulate(twin, rc)
        q = [float(x) for x in initial_state(twin)]
        got = []
        for i in (0, 1):
            ask(session, keys.emulator_cmd, m.Reset(q=(q[0], q[1]), qd=(q[2], q[3])), m.EmulatorReply)
            kp, kd = rc.gains(i, twin.gains)
            alpha, lp, ld = rc.learning_gains(i, twin.gains)
            ask(
                session,
                keys.controller_cmd,
                m.StartIteration(iteration=i, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld),
                m.ControllerReply,
            )
            sample = sums.recv()
            got.append(msgspec.json.decode(sample.payload.to_bytes(), type=m.IterationSummary))
        for s in got:
            assert not s.aborted, s.reason
            assert s.samples == twin.samples
        for s in got:  # deterministic: equals the offline twin
            assert s.max_e == pytest.approx(ref.at(s.iteration).max_e, abs=1e-6)
        sums.undeclare()
    finally:
        session.close()
        results = [stop(p, signal.SIGINT) for p in (ctl, emu)]
        print("controller:", results[0][1], "\nemulator:", results[1][1])
    for code, out in results:
        assert code == 0, out
    assert "rig controller: stopped" in results[0][1]
