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
from rig.supervisor.run import Options, Supervisor, retry_lines
from rig.zenoh_session import Keys, SourcedPublisher, config
from tests.procs import free_port
from tests.rig_helpers import emulator_status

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
        #: the SYNCs the controller has sent, and the emulator has counted (another origin: each
        #: counts from its own start); each command to either moves them on by one
        self.cycles = 1000
        self.em_offset = -37
        #: the next so many StartIterations come after the SYNC named (a supervisor starved that
        #: long between the emulator's answer and the start); the next so many resets are refused
        #: as for a SYNC that has passed; the next so many trials' first SYNC a drive missed
        self.starve_starts = 0
        self.starve_by = sync.COUNTER_MAX + 10
        self.refuse_resets = 0
        self.miss_first = 0
        #: the next so many armed resets do not take effect, and the emulator says so
        self.lose_resets = 0
        #: the next so many StartIterations find the drives stopped by this fault in the hold
        #: (ControllerStatus.fault, abort_reason, incidents), until an Enable
        self.stop_in_hold = 0
        self.hold_fault: dict[str, object] = {}
        self._stopped: dict[str, object] = {}
        #: the armed reset's counter, and the counter the last took effect at
        self._armed = 0
        self._reset_at = 0
        #: what the fake controller learned from: the (iteration, attempt) of each completed trial
        self.learned: list[tuple[int, int]] = []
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
            **self._stopped,  # type: ignore[arg-type]
            rig_time=self.rig_time,
            mode="stopped" if self._stopped else "hold",
            iteration=self.iteration,
            k=0,
            samples=10,
            settled=self.q == self.target,
            q=(self.q[0], self.q[1]),
            qd=(0.0, 0.0),
            cycles=self.cycles,
            clock=self.clock,
            nodes=(1, 2),
            memory_max=float(len(self.learned)),
            settings_read=self.clock == "realtime",
            sync_counter=sync.after(0, self.cycles),
        )

    def emulator_status(self) -> m.EmulatorStatus:
        return emulator_status(
            clock=self.clock,
            reset_armed=self._armed,
            reset_at=self._reset_at,
            sync_count=self.cycles + self.em_offset,
        )

    def _summary(self, cmd: m.StartIteration, reason: str | None = None) -> bytes:
        return m.encode(
            m.IterationSummary(
                iteration=cmd.iteration,
                attempt=cmd.attempt,
                samples=0,
                aborted=reason is not None,
                reason=reason,
                fault="timing" if reason else "",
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
            self.learned.append((cmd.iteration, cmd.attempt))
            self.q = [self.q[0] + 0.7, self.q[1] - 0.4]  # the trial ends far from the start
            self.target = list(self.q)  # and the controller holds there
        self._summaries.put(self._summary(cmd, reason))

    def _controller(self, query: zenoh.Query) -> None:
        cmd = m.decode_command(query.payload.to_bytes(), m.ControllerCommand)
        self.log.append(("controller", cmd))
        self.cycles += 1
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
        elif isinstance(cmd, m.Enable):
            self._stopped = {}
        elif isinstance(cmd, m.StartIteration) and (self._stopped or self.stop_in_hold):
            if not self._stopped:
                self.stop_in_hold -= 1
                self._stopped = self.hold_fault
            error = "a start refused: the drives are stopped"
            self._reply(
                "controller", query, cmd, m.ControllerReply(ok=False, error=error, status=self.status())
            )
            return
        elif isinstance(cmd, m.StartIteration):
            if cmd.at_sync and self.starve_starts:
                self.starve_starts -= 1
                self.cycles += self.starve_by
            if cmd.at_sync and cmd.at_sync <= self.cycles:  # as the controller words it
                error = f"a start at SYNC {cmd.at_sync} refused: that SYNC has passed (the controller has sent {self.cycles})"
                reply = m.ControllerReply(ok=False, error=error, status=self.status())
                self._reply("controller", query, cmd, reply)
                return
            self.iteration = cmd.iteration
            self._trial = cmd
            reason = None
            if cmd.at_sync and self.miss_first:
                self.miss_first -= 1
                reason = (
                    f"not an exact start: 1 drive(s) did not answer the trial's first SYNC ({cmd.at_sync})"
                )
            elif cmd.at_sync and self.lose_resets:
                self.lose_resets -= 1
                self._armed = 0
            elif cmd.at_sync:  # the reset armed for it takes effect at its first SYNC
                self._reset_at, self._armed = self._armed, 0
            threading.Timer(0.05, self._trial_ends, (cmd, reason)).start()
        elif isinstance(cmd, m.Abort) and (trial := self._trial) is not None:
            self._trial_ends(trial, cmd.reason)
        self._reply("controller", query, cmd, m.ControllerReply(ok=True, status=self.status()))

    def _emulator(self, query: zenoh.Query) -> None:
        cmd = m.decode_command(query.payload.to_bytes(), m.EmulatorCommand)
        self.log.append(("emulator", cmd))
        self.cycles += 1
        if isinstance(cmd, m.Reset) and cmd.at_sync and self.refuse_resets:
            self.refuse_resets -= 1
            error = f"a reset at SYNC {cmd.at_sync} refused: that SYNC has passed (it was the last one)"
            self._reply("emulator", query, cmd, m.EmulatorReply(ok=False, error=error))
            return
        if isinstance(cmd, m.Reset):
            self.arm_at_reset.append((self.q[0], self.q[1]))
            self.q = list(cmd.q)
            # the teleport leaves the hold target alone: that is the hazard under test
            self._armed = cmd.at_sync
        elif isinstance(cmd, m.CancelReset):
            self._armed = 0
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
            rig.retries = retry_lines(sup.retries)
            sup.close()
    finally:
        rig.close()
    assert [s.iteration for s in summaries] == list(range(iterations))
    return rig, (float(q0[0]), float(q0[1]))


def kinds(rig):
    return [type(c).__name__ for who, c in rig.log if not isinstance(c, m.GetStatus)]


def starts_and_resets(rig):
    return [c for _, c in rig.log if isinstance(c, m.StartIteration | m.Reset | m.CancelReset)]


def test_realtime_moves_to_the_start_arms_the_reset_then_starts_the_trial_at_its_sync(
    paper, sessions, tmp_path
):
    """The reset armed first, for the SYNC start_ahead past the controller's last; only then the
    trial started at that SYNC, named by the controller's count; the deadline counted from what the
    emulator had counted before the controller's count was read."""
    rig, q0 = run_supervisor(paper, sessions, "realtime", tmp_path)
    seq = kinds(rig)
    assert seq.count("Reset") == 3 and "CancelReset" not in seq and "Abort" not in seq
    for i, kind in enumerate(seq):
        if kind == "Reset":  # move, the iteration's conditions, the reset armed, the start
            assert seq[i - 2 : i + 2] == ["MoveTo", "SetScenario", "Reset", "StartIteration"], seq
    ahead = Options().start_ahead
    log = rig.log
    for n, (_, cmd) in enumerate(log):
        if isinstance(cmd, m.Reset):
            # just before: the emulator's status, then the controller's (each moved the count on)
            assert [(w, type(c)) for w, c in log[n - 2 : n]] == [
                ("emulator", m.GetStatus),
                ("controller", m.GetStatus),
            ]
            start = log[n + 1][1]
            assert isinstance(start, m.StartIteration)
            # the controller's count at its status, each command moving it on by one
            at_status = rig_cycles_at(log, n - 1)
            assert start.at_sync == at_status + ahead
            assert cmd.at_sync == sync.after(0, start.at_sync)  # the same SYNC's counter
            assert cmd.arm_by == at_status - 1 + rig.em_offset + ahead + sync.HORIZON
    assert rig.learned == [(0, 0), (1, 0), (2, 0)]
    near = Options().reset_near[0]
    for at in rig.arm_at_reset:  # the reset only removed a small remainder
        assert max(abs(a - b) for a, b in zip(at, q0, strict=True)) < near, (at, q0)


def rig_cycles_at(log, n):
    """The fake's SYNC count as its n-th logged command was answered (from 1000, one a command)."""
    return 1000 + n + 1


def test_a_start_refused_because_its_sync_passed_cancels_the_reset_learns_nothing_and_is_retried(
    paper, sessions, tmp_path, capsys
):
    """The reset armed in time, but the start reaching the controller a whole counter cycle and
    more after its SYNC (a starved supervisor): refused, so no trial runs and nothing is learned;
    the armed reset is cancelled at once (the retry moves the arm first, and a reset taking effect
    under that move would jump it); the attempt is tried again with a new SYNC, the cause named."""
    rig, _ = run_supervisor(paper, sessions, "realtime", tmp_path, starve_starts=1)
    got = starts_and_resets(rig)
    kinds_ = [type(c).__name__ for c in got]
    assert kinds_[:5] == ["Reset", "StartIteration", "CancelReset", "Reset", "StartIteration"], kinds_
    refused, retried = got[1], got[4]
    assert isinstance(refused, m.StartIteration) and isinstance(retried, m.StartIteration)
    assert (refused.iteration, refused.attempt, retried.iteration, retried.attempt) == (0, 0, 0, 1)
    assert retried.at_sync > refused.at_sync + sync.COUNTER_MAX  # a new SYNC, from the new count
    assert got[3].at_sync == sync.after(0, retried.at_sync)
    assert rig.learned == [(0, 1), (1, 0), (2, 0)]  # never from the refused attempt
    seq = kinds(rig)
    cancel = seq.index("CancelReset")
    assert seq[cancel - 1] == "StartIteration" and seq[cancel + 1 : cancel + 3] == ["MoveTo", "SetScenario"]
    assert "Abort" not in seq and "Enable" not in seq  # nothing ran: nothing to stop or recover from
    out = capsys.readouterr().out
    assert (
        f"iteration 0 attempt 1: not an exact start: the controller refused the start: a start at "
        f"SYNC {refused.at_sync} refused: that SYNC has passed" in out
    ), out
    assert rig.retries[0] == (
        "retries: 1 in 1 iteration(s) (machine stall 0, the rig's own 0, foreign traffic 0, "
        "unattributed 0, not an exact start 1)"
    )


def test_a_reset_the_emulator_refuses_is_never_followed_by_the_start(paper, sessions, tmp_path, capsys):
    """The emulator refuses the reset (its SYNC passed): the controller is never asked to start
    that attempt; a new SYNC is picked and armed, and the retry is named."""
    rig, _ = run_supervisor(paper, sessions, "realtime", tmp_path, refuse_resets=1)
    got = starts_and_resets(rig)
    assert [type(c).__name__ for c in got[:3]] == ["Reset", "Reset", "StartIteration"]
    assert got[2].attempt == 1 and got[0].at_sync != got[1].at_sync
    assert rig.learned == [(0, 1), (1, 0), (2, 0)]
    out = capsys.readouterr().out
    assert (
        "iteration 0 attempt 1: not an exact start: the emulator refused the reset for SYNC" in out
        and "that SYNC has passed (it was the last one); trying again" in out
    ), out
    assert rig.retries[0].endswith("not an exact start 1)")


def test_a_trial_the_controller_ended_at_its_first_sync_is_tried_again_naming_why(
    paper, sessions, tmp_path, capsys
):
    """A drive did not answer the trial's first SYNC: the controller ends that trial before its
    first step (its reset not known to have taken effect), and the supervisor recovers and tries
    again, naming the cause rather than the timing fault."""
    rig, _ = run_supervisor(paper, sessions, "realtime", tmp_path, miss_first=1)
    starts = [(c.iteration, c.attempt) for _, c in rig.log if isinstance(c, m.StartIteration)]
    assert starts == [(0, 0), (0, 1), (1, 0), (2, 0)]
    assert rig.learned == [(0, 1), (1, 0), (2, 0)]
    out = capsys.readouterr().out
    assert "iteration 0 attempt 1 aborted: not an exact start: 1 drive(s) did not answer" in out, out
    assert "the start was not exact; recovering and trying again" in out
    assert rig.retries[0].endswith("not an exact start 1)")


def test_a_completed_trial_whose_reset_did_not_take_effect_stops_the_run(paper, sessions, tmp_path, capsys):
    """Past every check before it, a trial completed and the emulator says its reset did not take
    effect at the trial's first SYNC: learned from a start that was not exact, the run stops
    rather than finish with numbers that are not an undisturbed run's."""
    rig, _ = run_supervisor(paper, sessions, "realtime", tmp_path, iterations=1, lose_resets=1)
    err = capsys.readouterr().err
    assert "iteration 0 was learned from a start that was not exact: the emulator's reset for SYNC" in err, (
        err
    )
    assert "did not take effect there (it took effect at counter 0)" in err
    assert [c.iteration for _, c in rig.log if isinstance(c, m.StartIteration)] == [0]


def test_lockstep_resets_without_moving(paper, sessions, tmp_path):
    # in lockstep nothing moves between trials, so a move could never finish: the reset is the start
    rig, q0 = run_supervisor(paper, sessions, "lockstep", tmp_path)
    seq = kinds(rig)
    assert "MoveTo" not in seq
    assert seq.count("Reset") == 3
    for i, kind in enumerate(seq):
        if kind == "Reset":  # when commanded, before the trial: no SYNC runs between them
            assert seq[i + 1] == "StartIteration", seq
    assert all(c.at_sync == 0 for _, c in rig.log if isinstance(c, m.Reset | m.StartIteration))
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


def hold_fault(stalled_ms: float) -> dict[str, object]:
    """A joint past its speed limit while the controller held the arm between trials, with a
    stall of the machine (the canary late too) of stalled_ms ending just before it (0: none)."""
    at = 5_000_000_000
    incidents = [m.TimingIncident("controller", at - 40_000_000, stalled_ms, "machine")] if stalled_ms else []
    return {
        "abort_reason": "joint2 at 5.530 rad/s: beyond its speed limit",
        "fault": "limit",
        "fault_ns": at,
        "incidents": incidents,
        "boot_id": "boot",
    }


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_drives_stopped_in_the_hold_by_a_machine_stall_are_recovered_and_the_iteration_tried_again(
    paper, sessions, tmp_path, capsys, clock
):
    """A limit tripped while holding between trials, beside a 40 ms stall of the machine: the
    stall moved the arm, not the law, so the drives are enabled again and the iteration is tried
    again from the start, the cause named; nothing was learned from the refused start."""
    rig, _ = run_supervisor(paper, sessions, clock, tmp_path, stop_in_hold=1, hold_fault=hold_fault(40.0))
    starts = [(c.iteration, c.attempt) for _, c in rig.log if isinstance(c, m.StartIteration)]
    assert starts == [(0, 0), (0, 1), (1, 0), (2, 0)]
    assert rig.learned == [(0, 1), (1, 0), (2, 0)]
    seq = kinds(rig)
    refused = seq.index("StartIteration")
    retried = seq.index("StartIteration", refused + 1)
    assert "Enable" in seq[refused:retried]
    out = capsys.readouterr().out
    assert (
        "iteration 0 attempt 1: controller stopped: joint2 at 5.530 rad/s: beyond its speed limit; "
        "machine stall of 40.0 ms" in out
    ), out
    assert rig.retries[0].startswith("retries: 1 in 1 iteration(s) (machine stall 1,"), rig.retries


def test_drives_stopped_in_the_hold_by_a_limit_without_a_stall_end_the_run_naming_it(
    paper, sessions, tmp_path, capsys
):
    """The same limit with no stall beside it is the law's doing: no retry, the run ends there
    and says why."""
    rig, _ = run_supervisor(
        paper, sessions, "realtime", tmp_path, iterations=0, stop_in_hold=1, hold_fault=hold_fault(0.0)
    )
    assert [c.attempt for _, c in rig.log if isinstance(c, m.StartIteration)] == [0]
    assert "Enable" not in kinds(rig) and rig.learned == []
    err = capsys.readouterr().err
    assert "controller stopped: joint2 at 5.530 rad/s: beyond its speed limit" in err, err


def test_the_run_says_which_realtime_trials_had_late_periods_beside_its_tables():
    """A realtime trial under --max-late is learned from with its late periods (docs/realtime.md:
    one 1.5 ms stop a trial moved rms e by up to 1.8x): the run's end names each such trial of
    the tables, says when there were none, and says nothing of lockstep or of aborted trials."""
    from msgspec.structs import replace

    from rig.supervisor.run import late_lines
    from tests.test_intake import summary

    def trial(i, late, clock="realtime", aborted=False):
        s = summary(iteration=i, samples=2000)
        return replace(s, clock=clock, aborted=aborted, timing=replace(TIMING, late_cycles=late))

    assert late_lines([trial(0, 5, "lockstep")]) == []
    assert late_lines([trial(0, 0), trial(1, 9, aborted=True)]) == [
        "late periods: none in the tables' trials"
    ]
    (line,) = late_lines([trial(0, 0), trial(1, 2), trial(2, 40)])
    assert "in 2 of the tables' 3 trials: iteration 1: 2 (0.10%), iteration 2: 40 (2.00%)" in line
    assert "--max-late" in line
