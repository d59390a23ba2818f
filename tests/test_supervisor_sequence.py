"""The supervisor's sequence of commands, against scripted peers over Zenoh on loopback:
no CAN, no physics. A fake controller answers like the real one (a move approaches its target
over a few status polls); a fake emulator records where the arm was at each reset."""

import threading
import time

import msgspec
import pytest
import zenoh

from rig import messages as m
from rig.channels import CONTROLLER_ITERATION
from rig.drive import sync
from rig.errors import RigError
from rig.offline.simulate import controllers, initial_state
from rig.runtime.ownership import Ownership, Provenance, client_from
from rig.supervisor.run import Options, Supervisor
from rig.zenoh_session import Keys, SourcedPublisher, config
from tests.procs import free_port

TIMING = m.TimingStats(0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0, "none")


class FakeRig:
    """Controller and emulator peers; `log` is the commands in the order they arrived. They answer
    as the real ones do: owned by the supervisor that claims them, each reply with its Provenance,
    each summary with its source information (and no samples, as the summary says)."""

    def __init__(self, session: zenoh.Session, keys: Keys, clock: str, start_q: tuple[float, float]) -> None:
        self.keys, self.clock = keys, clock
        self.q = list(start_q)
        self.target = list(start_q)
        self.log: list[tuple[str, object]] = []
        self.arm_at_reset: list[tuple[float, float]] = []
        self.session = session
        self.iteration: int | None = None
        self.stuck = False  # a move that never gets there (a disturbance, a blocked joint)
        #: the rig's time each status poll moves on, s, and polls per step of a move (a slow host)
        self.rig_time_per_poll = 0.0
        self.polls_per_step = 1
        self.rig_time = 0.0
        self._polls = 0
        #: the controller's last SYNC counter; armed resets whose SYNC the emulator is to miss
        self.sync = 100
        self.miss_resets = 0
        self._reset = (0, "")  # the last armed reset's (SYNC it took effect at, why it missed)
        #: the trial under way, which ends by its timer or by an abort, whichever comes first
        self._trial: m.StartIteration | None = None
        self._ends = threading.Lock()
        self._declared = [
            session.declare_queryable(keys.controller_cmd, self._controller),
            session.declare_queryable(keys.emulator_cmd, self._emulator),
            session.liveliness().declare_token(keys.alive("controller")),
            session.liveliness().declare_token(keys.alive("emulator")),
        ]
        self._summaries = SourcedPublisher(session.declare_publisher(keys.of(CONTROLLER_ITERATION)))
        self._owners = {"controller": Ownership(), "emulator": Ownership()}

    def _reply(self, who: str, query: zenoh.Query, cmd: object, reply: msgspec.Struct) -> None:
        att = query.attachment
        owner = self._owners[who]
        owner.admit(
            client_from(att.to_bytes() if att else None),
            isinstance(cmd, m.Claim),
            isinstance(cmd, m.GetStatus),
        )
        provenance = Provenance(publisher=str(self.session.zid()), taken=owner.taken)
        query.reply(query.key_expr, m.encode(reply), attachment=m.encode(provenance))

    def status(self) -> m.ControllerStatus:
        return m.ControllerStatus(
            rig_time=self.rig_time,
            mode="hold",
            iteration=self.iteration,
            k=0,
            samples=10,
            settled=self.q == self.target,
            q=(self.q[0], self.q[1]),
            qd=(0.0, 0.0),
            cycles=0,
            clock=self.clock,
            nodes=(1, 2),
            memory_max=0.0,
            settings_read=self.clock == "realtime",
        )

    def emulator_status(self) -> m.EmulatorStatus:
        timing = m.EmulatorTiming(
            syncs=0,
            late_rpdo=0,
            sync_to_tpdo_p50=0.0,
            sync_to_tpdo_p99=0.0,
            sync_wake_p50=0.0,
            sync_wake_p99=0.0,
            incidents=[],
            scheduling="none",
            boot_id="",
        )
        at, missed = self._reset
        return m.EmulatorStatus(
            rig_time=0.0,
            clock=self.clock,
            timing="cia402",
            t=0.0,
            k=0,
            syncs=0,
            payload=0.0,
            disturbance=False,
            friction=False,
            drives=[],
            rejected=[],
            emcy=[],
            frames_in=0,
            frames_out=0,
            loop_timing=timing,
            reset_at=at,
            reset_missed=missed,
        )

    def _summary(self, cmd: m.StartIteration, reason: str | None = None) -> bytes:
        return m.encode(
            m.IterationSummary(
                iteration=cmd.iteration,
                attempt=cmd.attempt,
                samples=0,
                aborted=reason is not None,
                reason=reason,
                fault="command" if reason else "",
                fault_ns=0,
                kp=cmd.kp,
                kd=cmd.kd,
                max_e=(0.0, 0.0),
                rms_e=(0.0, 0.0),
                max_F=(0.0, 0.0),
                max_tau=(0.0, 0.0),
                rig_time=0.0,
                clock=self.clock,
                timing=TIMING,
            )
        )

    def _trial_ends(self, cmd: m.StartIteration, reason: str | None = None) -> None:
        with self._ends:
            if self._trial is not cmd:
                return
            self._trial = None
        if reason is None:
            self.q = [self.q[0] + 0.7, self.q[1] - 0.4]  # the trial ends far from the start
            self.target = list(self.q)  # and the controller holds there
        self._summaries.put(self._summary(cmd, reason))

    def _controller(self, query: zenoh.Query) -> None:
        cmd = m.decode_command(query.payload.to_bytes(), m.ControllerCommand)
        self.log.append(("controller", cmd))
        if isinstance(cmd, m.MoveTo):
            self.target = list(cmd.q)
        elif isinstance(cmd, m.GetStatus):
            self.rig_time += self.rig_time_per_poll
            self._polls += 1
        if isinstance(cmd, m.GetStatus) and not self.stuck and self._polls % self.polls_per_step == 0:
            # each step halves the distance to the target, then snaps: a move takes a few polls
            self.q = [
                t if abs(t - q) < 1e-3 else q + (t - q) / 2 for q, t in zip(self.q, self.target, strict=True)
            ]
        elif isinstance(cmd, m.StartIteration):
            self.iteration = cmd.iteration
            self._trial = cmd
            threading.Timer(0.05, self._trial_ends, (cmd,)).start()
            first = sync.after(self.sync, cmd.start_in) if cmd.start_in else None
            reply = m.ControllerReply(ok=True, status=self.status(), first_sync=first)
            self._reply("controller", query, cmd, reply)
            return
        elif isinstance(cmd, m.Abort) and (trial := self._trial) is not None:
            self._trial_ends(trial, cmd.reason)
        self._reply("controller", query, cmd, m.ControllerReply(ok=True, status=self.status()))

    def _emulator(self, query: zenoh.Query) -> None:
        cmd = m.decode_command(query.payload.to_bytes(), m.EmulatorCommand)
        self.log.append(("emulator", cmd))
        if isinstance(cmd, m.Reset):
            self.arm_at_reset.append((self.q[0], self.q[1]))
            self.q = list(cmd.q)
            # the teleport leaves the hold target alone: that is the hazard under test
            if cmd.at_sync and self.miss_resets:
                self.miss_resets -= 1
                self._reset = (0, f"the reset armed for SYNC {cmd.at_sync} did not take effect: lost")
            elif cmd.at_sync:
                self._reset = (cmd.at_sync, "")
        self._reply("emulator", query, cmd, m.EmulatorReply(ok=True, status=self.emulator_status()))

    def close(self) -> None:
        for d in (*self._declared, self._summaries):
            d.undeclare()


@pytest.fixture
def sessions():
    port = free_port()
    hub = zenoh.open(config([f"tcp/127.0.0.1:{port}"]))
    peer = zenoh.open(config(connect=[f"tcp/127.0.0.1:{port}"]))
    yield hub, peer
    peer.close()
    hub.close()


def run_supervisor(
    paper, sessions, clock, tmp_path, emulator="yes", stuck=False, iterations=3, settle_timeout=None, **pace
):
    hub, peer = sessions
    keys = Keys(f"seq{time.monotonic_ns() % 10**9}")
    scenario = msgspec.structs.replace(
        paper, iterations=msgspec.structs.replace(paper.iterations, last=2, report=[1])
    )
    q0 = initial_state(scenario)
    rig = FakeRig(peer, keys, clock, (float(q0[0]) + 0.3, float(q0[1]) - 0.2))
    tmp_path.mkdir(exist_ok=True)
    rig.stuck = stuck
    for k, v in pace.items():
        setattr(rig, k, v)
    try:
        sup = Supervisor(
            hub,
            keys,
            scenario,
            controllers(scenario, ["AILC"])[0],
            tmp_path / "run.mcap",
            options=Options(
                quiet=True,
                use_emulator=emulator,
                settle_timeout=settle_timeout or (1.0 if stuck else 5.0),
                background_in_realtime=False,
            ),
        )
        try:
            summaries = sup.run(threading.Event())
        finally:
            sup.close()
    finally:
        rig.close()
    assert [s.iteration for s in summaries] == list(range(iterations))
    return rig, (float(q0[0]), float(q0[1]))


def kinds(rig):
    return [type(c).__name__ for who, c in rig.log if not isinstance(c, m.GetStatus)]


def test_realtime_moves_to_the_start_then_arms_the_reset_for_the_trials_first_sync(paper, sessions, tmp_path):
    rig, q0 = run_supervisor(paper, sessions, "realtime", tmp_path)
    seq = kinds(rig)
    assert seq.count("Reset") == 3
    for i, kind in enumerate(seq):
        if kind == "Reset":  # move, the iteration's conditions, the start SYNCs ahead, its reset
            assert seq[i - 3 : i] == ["MoveTo", "SetScenario", "StartIteration"], seq
    starts = [c for _, c in rig.log if isinstance(c, m.StartIteration)]
    resets = [c for _, c in rig.log if isinstance(c, m.Reset)]
    ahead = Options().start_ahead
    assert [s.start_in for s in starts] == [ahead] * 3
    assert [r.at_sync for r in resets] == [sync.after(rig.sync, ahead)] * 3
    near = Options().reset_near[0]
    for at in rig.arm_at_reset:  # the reset only removed a small remainder
        assert max(abs(a - b) for a, b in zip(at, q0, strict=True)) < near, (at, q0)


def test_a_realtime_reset_that_missed_its_sync_is_an_attempt_tried_again_naming_why(
    paper, sessions, tmp_path, capsys
):
    """The emulator says the reset armed for the trial's first SYNC never took effect: the
    trial is aborted (it would learn from a start that is not the start), recovered from and
    tried again, and the retry names the cause."""
    rig, _ = run_supervisor(paper, sessions, "realtime", tmp_path, miss_resets=1)
    aborts = [c for _, c in rig.log if isinstance(c, m.Abort)]
    assert [a.reason for a in aborts] == [
        f"not an exact start: the reset armed for SYNC {sync.after(rig.sync, Options().start_ahead)} did not take effect: lost"
    ]
    starts = [(c.iteration, c.attempt) for _, c in rig.log if isinstance(c, m.StartIteration)]
    assert starts == [(0, 0), (0, 1), (1, 0), (2, 0)]
    out = capsys.readouterr().out
    assert "iteration 0 attempt 1 aborted: not an exact start: the reset armed for SYNC" in out, out
    assert "the start was not exact; recovering and trying again" in out


def test_lockstep_resets_without_moving(paper, sessions, tmp_path):
    # in lockstep nothing moves between trials, so a move could never finish: the reset is the start
    rig, q0 = run_supervisor(paper, sessions, "lockstep", tmp_path)
    seq = kinds(rig)
    assert "MoveTo" not in seq
    assert seq.count("Reset") == 3
    for i, kind in enumerate(seq):
        if kind == "Reset":  # when commanded, before the trial: no SYNC runs between them
            assert seq[i + 1] == "StartIteration", seq
    assert all(c.at_sync == 0 for _, c in rig.log if isinstance(c, m.Reset))
    assert all(c.start_in == 0 for _, c in rig.log if isinstance(c, m.StartIteration))
    assert (
        max(abs(a - b) for a, b in zip(rig.arm_at_reset[1], q0, strict=True)) > 0.3
    )  # far: the fake really moved


def test_without_an_emulator_a_move_that_never_settles_ends_the_run_saying_where_the_arm_is(
    paper, sessions, tmp_path, capsys
):
    rig, q0 = run_supervisor(paper, sessions, "lockstep", tmp_path, emulator="no", stuck=True, iterations=0)
    assert "Reset" not in kinds(rig) and kinds(rig).count("MoveTo") == 1
    err = capsys.readouterr().err
    assert "arm did not settle at the start state within 1 s (last q = (" in err, err
    assert "rig controller --settle" in err


def test_a_lockstep_move_slowed_by_the_host_is_timed_by_the_rigs_clock(paper, sessions, tmp_path, capsys):
    """In lockstep the arm moves by the rig's time: a loaded host that makes a move take longer
    than the timeout in wall time (here 40 polls, about 2 s, for a timeout of 1 s) is waited for
    while the rig's time moves on; a move that takes longer in the rig's time is not."""
    slow = {"rig_time_per_poll": 1e-3, "polls_per_step": 4}
    rig, _ = run_supervisor(
        paper, sessions, "lockstep", tmp_path / "slow", emulator="no", settle_timeout=1.0, **slow
    )
    assert rig._polls > 3 * 30  # three moves of about 36 polls each, 50 ms apart: each over 1 s
    stuck = {"rig_time_per_poll": 0.3, "polls_per_step": 1}
    run_supervisor(
        paper, sessions, "lockstep", tmp_path / "stuck", emulator="no", stuck=True, iterations=0, **stuck
    )
    assert "arm did not settle at the start state within 1 s of rig time (last q" in capsys.readouterr().err


def test_a_second_process_answering_the_controllers_commands_stops_the_run(paper, sessions, tmp_path):
    """Every answer is collected: a stranger's queryable that answers beside the controller (it
    could as well say anything) ends the run before it starts, naming both."""
    hub, peer = sessions
    keys = Keys(f"two{time.monotonic_ns() % 10**9}")
    scenario = msgspec.structs.replace(
        paper, iterations=msgspec.structs.replace(paper.iterations, last=1, report=[1])
    )
    q0 = initial_state(scenario)
    rig = FakeRig(peer, keys, "lockstep", (float(q0[0]), float(q0[1])))
    stranger = peer.declare_queryable(
        keys.controller_cmd, lambda q: q.reply(q.key_expr, m.encode(m.ControllerReply(ok=True)))
    )
    try:
        sup = Supervisor(
            hub,
            keys,
            scenario,
            controllers(scenario, ["AILC"])[0],
            tmp_path / "run.mcap",
            options=Options(quiet=True, use_emulator="yes", background_in_realtime=False),
        )
        try:
            with pytest.raises(
                RigError, match=r"controller/cmd: 2 answers to Claim, from .*: another peer serves"
            ):
                sup.run(threading.Event())
        finally:
            sup.close()
    finally:
        stranger.undeclare()
        rig.close()
