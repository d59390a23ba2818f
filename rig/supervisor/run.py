"""The supervisor: runs the experiment over Zenoh and logs it to MCAP.

For each iteration: gains from the schedule (the core's code), the
iteration's payload and disturbance to the emulator, the arm to its start
state (the emulator's reset when there is one; else a joint-space move by the
controller with a settle check, as a real rig needs), the trial, its summary.
Everything the rig publishes is written to the run's MCAP file as received.

An exact start in realtime, where SYNCs run between trials: the arm moved near
the start, a SYNC Options.start_ahead SYNCs past the controller's last is picked;
the emulator's reset is armed for it first, and only then is the controller asked
to start the trial there, so that no trial runs without its reset armed. The
reset takes effect at that SYNC, before the drives sample, so the trial's first
sample is the start state as in lockstep. A start that could not be made so (the
reset refused, the start refused because its SYNC passed meanwhile, a drive not
answering that SYNC) runs nothing and learns nothing, and is tried again, named
(docs/realtime.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import secrets
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import msgspec
import zenoh

from rig import __version__, foxglove_layout
from rig import messages as m
from rig.arm.model import ArmModel, arm_model
from rig.channels import CONTROLLER_ITERATION
from rig.config import ResolvedController, Scenario
from rig.controller.timing import LATE_NS
from rig.drive import sync
from rig.errors import BusyError, RigError
from rig.runtime.incidents import MACHINE, attribute, from_messages
from rig.runtime.ownership import Client, Provenance, provenance_from
from rig.runtime.realtime import background_priority
from rig.scenario import conditions, initial_state
from rig.supervisor.intake import Intake, Rejected, TelemetryMismatchError
from rig.supervisor.live import Live
from rig.supervisor.mcap_log import LogWriteError, RunLog
from rig.tables import report
from rig.tables.results import IterationResult
from rig.vocabulary import Clock, FaultKind, Mode
from rig.zenoh_session import Keys


class RunAbortedError(RigError):
    """The run cannot go on; the message says why (told in one line, rig.cli.main)."""


class ControllerStoppedError(RunAbortedError):
    """The controller stopped the drives outside a trial (a fault while moving or holding)."""

    def __init__(self, message: str, status: m.ControllerStatus) -> None:
        super().__init__(message)
        self.status = status


#: faults after which an iteration is tried again: the bus's timing, a drive's fault
RETRIED_FAULTS = (FaultKind.TIMING, FaultKind.DRIVE)
#: faults tried again only beside a machine stall: the stall, not the law, moved the arm there (a
#: torque held through tens of milliseconds sends a light joint past its speed limit)
STALL_RETRIED_FAULTS = (FaultKind.LIMIT, FaultKind.DIVERGENCE)
#: --emulator auto: how long to look for an emulator once the controller is there, s
EMULATOR_WAIT = 3.0
#: how long a trial's summary may take: start-up of the trial plus its duration, generously
SUMMARY_WAIT = 30.0
SUMMARY_WAIT_PER_S = 20.0
#: Retry.cause of an attempt whose start could not be made exact
START = "start"
#: foreign messages named one by one in the run's log, beyond which they are only counted
FOREIGN_NAMED = 20
#: the live table's columns (header, width) around its error columns (live_table)
TABLE_HEAD = (("iter", 4), ("try", 3), ("K_p", 7))
TABLE_TAIL = (("max|F1|", 9), ("p99 us", 7), ("floor", 5), ("late", 5), ("miss", 5), ("lRPDO", 5))
#: tasks of up to this many axes show each axis's error; larger ones the worst position axis and
#: the worst rotation axis
AXES_SHOWN = 3


def error_columns(axes: tuple[str, ...]) -> list[tuple[str, tuple[int, ...]]]:
    """The live table's error columns: (label, the axes it takes the largest of)."""
    if len(axes) <= AXES_SHOWN:
        return [(f"e{i + 1}", (i,)) for i in range(len(axes))]
    groups = [
        ("pos", tuple(i for i, a in enumerate(axes) if not a.startswith("r"))),
        ("rot", tuple(i for i, a in enumerate(axes) if a.startswith("r"))),
    ]
    return [(label, idx) for label, idx in groups if idx]


def live_table(axes: tuple[str, ...]) -> tuple[tuple[str, int], ...]:
    """The live table's columns (header, width) for a task of these axes."""
    errors = error_columns(axes)
    return (
        TABLE_HEAD
        + tuple((f"max|{label}|", 8) for label, _ in errors)
        + tuple((f"rms {label}", 8) for label, _ in errors)
        + TABLE_TAIL
    )


@dataclass(frozen=True)
class Silence:
    """An injected fault: the emulated drives answer nothing for `syncs` SYNCs from SYNC `at`
    after the reset, on the first attempt at `iteration`."""

    iteration: int
    at: int
    syncs: int


@dataclass(frozen=True)
class Retry:
    """An aborted attempt and why: cause "machine", "own", "foreign" or "unattributed" (a retried
    fault), START (a start that could not be made exact), or "" where the fault is not one to retry."""

    #: None: the drives' bring-up, before the first iteration
    iteration: int | None
    attempt: int
    reason: str
    cause: str
    text: str


@dataclass(frozen=True)
class Options:
    continue_on_abort: bool = False
    quiet: bool = False
    wait_for_processes: float = 60.0
    settle_timeout: float = 20.0
    #: realtime with an emulator: how near the start the move must bring the arm before the
    #: emulator's reset snaps it there (rad, rad/s). The jump the hold PID then sees is this small;
    #: loose enough for the hold's response to the paper's disturbance (0.02 rad at 3 kg).
    reset_near: tuple[float, float] = (0.05, 0.5)
    use_emulator: str = "auto"  # "auto", "yes", "no"
    #: tries per iteration: a trial stopped by a timing or drive fault is run again
    attempts: int = 3
    #: realtime with an emulator: a trial starts at the SYNC this many past the controller's last
    #: when the start is picked (below rig.drive.sync.HORIZON), the time the emulator's reset and
    #: the controller's start have to be in place in
    start_ahead: int = 100
    silences: tuple[Silence, ...] = ()
    #: lower the supervisor's CPU priority when the rig runs in realtime
    background_in_realtime: bool = True
    #: the wait for a trial's summary (SUMMARY_WAIT and SUMMARY_WAIT_PER_S), stretched by this
    summary_wait_scale: float = 1.0

    def stretched(self, factor: float) -> Options:
        """Every wait stretched by factor (very slow hosts, software-emulated VMs), as
        rig.controller.options.ControllerOptions.stretched does the controller's."""
        return dataclasses.replace(
            self,
            wait_for_processes=self.wait_for_processes * factor,
            settle_timeout=self.settle_timeout * factor,
            summary_wait_scale=self.summary_wait_scale * factor,
        )


class Supervisor:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        scenario: Scenario,
        controller: ResolvedController,
        out: Path,
        scenario_text: bytes = b"",
        options: Options | None = None,
        live: Live | None = None,
    ) -> None:
        """live: serve the run to Foxglove as it is logged."""
        self.session = session
        self.keys = keys
        self.scenario = scenario
        self.controller = controller
        self.options = options or Options()
        self.out = out
        self.arm = arm_model(scenario)
        self.table = live_table(self.arm.axis_names)
        self.log = RunLog(
            out, self.arm.description, live=live, shape=(self.arm.n, self.arm.m), axes=self.arm.axis_names
        )
        self.scenario_text = scenario_text
        self.present: set[str] = set()
        self.lost: list[str] = []
        #: the last attempt at each iteration, and every attempt
        self.summaries: dict[int, m.IterationSummary] = {}
        self.attempts: dict[tuple[int, int], m.IterationSummary] = {}
        self.retries: list[Retry] = []
        self.use_emulator = False
        self.realtime = False
        prefix = f"rig/{keys.rig_id}/"
        self._prefix = prefix
        #: what arrives, judged before it is the run's (rig.supervisor.intake)
        self.intake = Intake(joints=scenario.n, task_axes=scenario.m)
        self._all = session.declare_subscriber(prefix + "**", zenoh.handlers.FifoChannel(1 << 20))
        self._alive = session.liveliness().declare_subscriber(
            keys.alive_all, zenoh.handlers.FifoChannel(256), history=True
        )
        #: this run's own liveliness token, on a key of its own: the processes it claims watch
        #: that key and its session, not any token another peer may hold (rig.runtime.ownership)
        self._alive_key = keys.alive("supervisor") + "/" + secrets.token_hex(8)
        self._token: zenoh.LivelinessToken | None = None
        self.client = Client.new(
            f"supervisor {session.zid()} (run {out})", alive=self._alive_key, zid=str(session.zid())
        )
        #: the Zenoh id of the process that answers each command key, from its claim on
        self._repliers: dict[str, str] = {}
        #: the publisher each claimed process named in its reply, and the commands sent it since
        self._provenance: dict[str, str] = {}
        self._sent: dict[str, int] = {}
        #: the (iteration, attempt) whose summary is awaited; others are not this run's
        self._awaited: tuple[int, int] | None = None

    # --- plumbing ----------------------------------------------------------------

    def say(self, text: str, level: str = "info") -> None:
        with contextlib.suppress(LogWriteError):  # said on the terminal all the same
            self.log.log(level, text)
        if not self.options.quiet or level != "info":
            print(text, file=sys.stderr if level == "error" else sys.stdout, flush=True)

    def pump(self) -> int:
        """Judge what has arrived (rig.supervisor.intake) and write the run's to the log; track
        summaries and who is alive. RunAbortedError where the run's telemetry disagrees with
        itself or the log cannot be written."""
        n = 0
        while (s := self._all.try_recv()) is not None:
            si = s.source_info
            source = (str(si.source_id.zid), si.source_sn) if si is not None else None
            self._take(str(s.key_expr)[len(self._prefix) :], s.payload.to_bytes(), source)
            n += 1
        while (a := self._alive.try_recv()) is not None:
            who = str(a.key_expr).rsplit("/", 1)[-1]
            if who == "supervisor":
                continue  # itself, or another that the processes refuse
            if a.kind == zenoh.SampleKind.PUT:
                self.present.add(who)
            elif who in self.present:
                self.present.discard(who)
                self.lost.append(who)
                self.say(f"{who} disappeared (its liveliness token is gone)", "error")
        return n

    def _take(self, suffix: str, payload: bytes, source: tuple[str, int] | None) -> None:
        try:
            msg = self.intake.admit(suffix, payload, source)
            if msg is None:  # its process is still to be claimed
                return
            if isinstance(msg, Rejected):
                self._foreign(msg)
                return
            if isinstance(msg, m.IterationSummary):
                self._summary(msg, payload)
                return
            self.log.record(suffix, payload, msg)
            self.log.maybe_flush()
        except TelemetryMismatchError as exc:
            raise RunAbortedError(str(exc)) from None
        except LogWriteError as exc:
            raise RunAbortedError(str(exc)) from None

    def _summary(self, summary: m.IterationSummary, payload: bytes) -> None:
        """The summary of the trial awaited, once it agrees with its samples; any other is foreign."""
        trial = (summary.iteration, summary.attempt)
        if trial != self._awaited:
            why = (
                f"a summary of iteration {summary.iteration}, attempt {summary.attempt + 1}, that this "
                "run is not waiting for"
            )
            self._foreign(Rejected(CONTROLLER_ITERATION.suffix, why, len(payload)))
            return
        self.intake.check_summary(summary)  # before it is written: a forged one never is
        self.log.record(CONTROLLER_ITERATION.suffix, payload, summary)
        self._awaited = None
        self.summaries[summary.iteration] = summary
        self.attempts[trial] = summary
        self.log.paths(summary.iteration, summary.attempt)
        self.log.iteration_done(summary.iteration)

    def _foreign(self, r: Rejected) -> None:
        """A message that is not the run's: counted, and the first few named in the log."""
        if sum(self.intake.foreign.values()) <= FOREIGN_NAMED:
            text = f"foreign message on {r.suffix} ({r.size} bytes), not the run's: {r.reason}"
            with contextlib.suppress(LogWriteError):
                self.log.log("warning", text, name="intake")
            if not self.options.quiet:
                print(text, flush=True)

    def wait(self, done: object, timeout: float, stop: threading.Event, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not done():  # type: ignore[operator]
            if stop.is_set():
                raise RunAbortedError("stopped by signal")
            if "controller" in self.lost:
                raise RunAbortedError("controller lost")
            if time.monotonic() > deadline:
                raise RunAbortedError(f"timed out after {timeout:g} s waiting for {what}")
            if self.pump() == 0:
                time.sleep(0.001)

    def ask(
        self, key: str, cmd: msgspec.Struct, kind: type, timeout: float = 10.0, refused_ok: bool = False
    ) -> Any:
        """The reply to `cmd` (what has arrived logged first); BusyError if another supervisor
        owns the process, RunAbortedError if it did not answer or (unless refused_ok) refused."""
        self.pump()
        return self._query(key, cmd, kind, timeout, refused_ok)

    def _query(
        self, key: str, cmd: msgspec.Struct, kind: type, timeout: float, refused_ok: bool = False
    ) -> Any:
        """Every answer is collected (no consolidation): two processes answering one key is a
        stranger serving it, and answers must come from the process claimed on it. An error
        without a replier (Zenoh's own timeout for a queryable that never finished) beside an
        answer is not one: the answer is what counts."""
        who = self.client.encode()
        replies = list(
            self.session.get(
                key,
                payload=m.encode(cmd),
                attachment=who,
                timeout=timeout,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
        )
        answers = [r for r in replies if r.ok is not None or r.replier_id is not None] or replies
        if not answers:
            raise RunAbortedError(f"no answer on {key} within {timeout:g} s")
        repliers = sorted({str(r.replier_id.zid) for r in answers if r.replier_id is not None})
        if len(repliers) > 1 or len(answers) > 1:
            raise RunAbortedError(
                f"{key}: {len(answers)} answers to {type(cmd).__name__}, from "
                f"{', '.join(repliers) or 'unknown'}: another peer serves the same "
                "commands; the run will not go on beside it"
            )
        r = answers[0]
        replier = repliers[0] if repliers else ""
        if self._repliers.setdefault(key, replier) != replier:
            raise RunAbortedError(
                f"{key}: an answer from {replier}, not from the process this run claimed "
                f"({self._repliers[key]})"
            )
        if r.ok is None:
            err = r.err.payload.to_string() if r.err is not None else "no reply"
            raise RunAbortedError(f"{key}: {err}")
        try:
            reply: Any = msgspec.json.decode(r.ok.payload.to_bytes(), type=kind)
        except (msgspec.ValidationError, msgspec.DecodeError) as exc:
            raise RunAbortedError(f"{key}: an answer that is not a {kind.__name__}: {exc}") from None
        if reply.owner is not None:  # the error names the owner (rig.runtime.ownership)
            raise BusyError(reply.error or f"owned by {reply.owner}")
        att = r.ok.attachment
        self._count_taken(key, cmd, reply, provenance_from(att.to_bytes() if att is not None else None))
        if not reply.ok and not refused_ok:
            raise RunAbortedError(f"{key} refused {type(cmd).__name__}: {reply.error}")
        return reply

    def _count_taken(self, key: str, cmd: msgspec.Struct, reply: Any, prov: Provenance | None) -> None:
        """From the claim on, every command this run sends is one the process takes from its owner:
        a process that took more took some from another peer holding a copy of the run's token."""
        if isinstance(cmd, m.Claim) and reply.ok:
            self._sent[key] = 0
            if prov is not None:
                self._provenance[key] = prov.publisher
        if key not in self._sent:
            return
        if not isinstance(cmd, m.GetStatus):
            self._sent[key] += 1
        if prov is None:
            raise RunAbortedError(
                f"{key}: an answer that does not say where its telemetry comes from, nor "
                "what it took from its owner"
            )
        if prov.taken != self._sent[key]:
            raise RunAbortedError(
                f"{key}: it took {prov.taken} commands under this run's token, of which "
                f"this supervisor sent {self._sent[key]}: another peer has a copy of the "
                "token"
            )

    # --- the run --------------------------------------------------------------------

    def run(self, stop: threading.Event) -> list[m.IterationSummary]:
        s, c = self.scenario, self.controller
        self._write_metadata()
        self.log.geometry()
        self.use_emulator = self._find_processes(stop)
        self._claim()
        self.say(
            f"run: {c.name} on scenario {s.name!r}, iterations {s.first_iteration}..{s.iterations.last}, "
            f"start by {'emulator reset' if self.use_emulator else 'return-to-start move'}, "
            f"up to {self.options.attempts} attempts per iteration; log {self.out}"
        )
        self._bring_up(stop)
        self.ask(self.keys.controller_cmd, configure(s), m.ControllerReply)
        self.realtime = self._status().clock == Clock.REALTIME
        if self.realtime and self.options.background_in_realtime:
            # the log can wait; the controller's and emulator's cycles cannot (measured on a
            # 2-core VM, realtime runs of 7 iterations: 6 of 8 completed with this, 0 of 4 without)
            self.say(f"realtime: the supervisor steps back ({background_priority()})")
        if not self.options.quiet:
            print(" ".join(f"{n:>{w}}" for n, w in self.table), flush=True)
        try:
            for i in s.iteration_numbers:
                if not self._iteration(i, stop):
                    break
            # a command taken after the last one this run sent is seen in the count of one more
            self._status()
            if self.use_emulator:
                self.ask(self.keys.emulator_cmd, m.GetStatus(), m.EmulatorReply)
        except (RunAbortedError, LogWriteError) as exc:
            self.say(f"run ended early: {exc}", "error")
            if "controller" not in self.lost:
                with contextlib.suppress(RigError, zenoh.ZError):  # best effort while ending the run
                    # not `ask`: the log may be what failed
                    self._query(self.keys.controller_cmd, m.Abort(reason=str(exc)), m.ControllerReply, 2.0)
        finally:
            deadline = time.monotonic() + 0.5  # the last messages in flight
            with contextlib.suppress(RunAbortedError):  # a log that failed has said so already
                while time.monotonic() < deadline:
                    if self.pump() == 0:
                        time.sleep(0.01)
        return [self.summaries[i] for i in sorted(self.summaries)]

    def _bring_up(self, stop: threading.Event) -> None:
        """Until the drives are up and holding. A controller announces itself before its drives
        are up (in realtime it enables them in its first cycles), so a stall of the machine may
        stop them in those cycles as in any other: recovered as an iteration's attempt is."""
        for attempt in range(self.options.attempts):
            try:
                if attempt:
                    self._recover(stop)
                self._poll_until(
                    lambda st: st.mode == Mode.HOLD,
                    "the drives were not brought up and holding",
                    stop,
                    timeout=self.options.wait_for_processes,
                )
                return
            except ControllerStoppedError as exc:
                retry = self._stopped_retry(None, attempt, exc)
                if retry.cause == "" or attempt + 1 == self.options.attempts:
                    raise
                self.retries.append(retry)
                self.say(f"bring-up attempt {attempt + 1}: {exc}; {retry.text}; recovering", "warning")

    def _claim(self) -> None:
        """Announce this run (its own token), then become the owner of the controller (and the
        emulator): BusyError if another supervisor is. From here on their telemetry is judged by
        the publisher each named."""
        self._token = self.session.liveliness().declare_token(self._alive_key)
        keys = [self.keys.controller_cmd] + ([self.keys.emulator_cmd] if self.use_emulator else [])
        for key, kind, who in zip(
            keys, (m.ControllerReply, m.EmulatorReply), ("controller", "emulator"), strict=False
        ):
            self.ask(key, m.Claim(), kind)
            # what waited for this claim first: a newer message of the process must not pass it
            for suffix, payload, source in self.intake.claimed(who, self._provenance[key]):
                self._take(suffix, payload, source)
        for suffix, payload, source in self.intake.settle():
            self._take(suffix, payload, source)

    def _find_processes(self, stop: threading.Event) -> bool:
        """Wait for the controller; whether an emulator is there to use."""
        self.wait(
            lambda: "controller" in self.present, self.options.wait_for_processes, stop, "the controller"
        )
        if self.options.use_emulator == "yes":
            self.wait(
                lambda: "emulator" in self.present, self.options.wait_for_processes, stop, "the emulator"
            )
            return True
        if self.options.use_emulator == "no":
            return False
        deadline = time.monotonic() + EMULATOR_WAIT
        while "emulator" not in self.present and time.monotonic() < deadline:
            self.pump()
            time.sleep(0.01)
        return "emulator" in self.present

    def _iteration(self, i: int, stop: threading.Event) -> bool:
        """Iteration i, tried again after a fault up to Options.attempts times (the learning
        memory is untouched by an aborted trial). A fault while recovering or moving to the
        start, or while holding it there until the start, uses up an attempt too. True if the run
        goes on."""
        recover = False
        for attempt in range(self.options.attempts):
            last = attempt + 1 == self.options.attempts
            try:
                if recover:
                    self._recover(stop)
                recover = True
                self._prepare_start(i, stop)
                r = self._trial(i, attempt, stop)
            except ControllerStoppedError as exc:
                retry = self._stopped_retry(i, attempt, exc)
                if retry.cause == "" or last:
                    raise
                self.retries.append(retry)
                self.say(f"iteration {i} attempt {attempt + 1}: {exc}; {retry.text}; recovering", "warning")
                continue
            if isinstance(r, str):  # not started: the drives hold as they did, nothing learned
                reason = f"{m.NOT_EXACT}: {r}"
                self.retries.append(Retry(i, attempt, reason, START, "the start was not exact"))
                if last:
                    self.say(f"iteration {i}: {reason}; no attempt left of {self.options.attempts}", "error")
                    return False
                self.say(f"iteration {i} attempt {attempt + 1}: {reason}; trying again", "warning")
                recover = False
                continue
            emulator = self._emulator_timing()
            self._print_row(r, emulator)
            if not r.aborted:
                return True
            if (r.reason or "").startswith(m.NOT_EXACT):  # the controller's: a drive missed its first SYNC
                retry = Retry(i, attempt, r.reason or "", START, "the start was not exact")
            else:
                retry = self._attribute(
                    i,
                    attempt,
                    r.reason or "",
                    r.fault,
                    r.fault_ns,
                    r.timing.incidents,
                    r.timing.boot_id,
                    r.rig_time,
                    emulator,
                    r.timing,
                )
            if retry.cause == "" or last:
                self.say(
                    f"iteration {i} aborted: {r.reason}" + (f" ({retry.text})" if retry.text else ""), "error"
                )
                if retry.cause and last:
                    self.say(f"iteration {i}: no attempt left of {self.options.attempts}", "error")
                if not self.options.continue_on_abort:
                    return False
                self._recover(stop)
                return True
            self.retries.append(retry)
            self.say(
                f"iteration {i} attempt {attempt + 1} aborted: {r.reason}; {retry.text}; "
                "recovering and trying again",
                "warning",
            )
        return False

    def _prepare_start(self, i: int, stop: threading.Event) -> None:
        """The arm at the start state, with iteration i's conditions."""
        q0, qd0 = self._start_state()
        payload, dist, fric = conditions(self.scenario, i)
        if not self.use_emulator:
            self._move_to(q0)
            self._wait_settled(stop)
            return
        # In lockstep nothing moves between trials (no SYNC), so the reset alone gives an exact
        # start. In realtime the controller holds the last trial's end pose all along: a reset
        # alone would teleport the arm under that hold, and the PID's jump can fault a drive on
        # joint speed. So move to the start first, then let the reset, at the trial's first SYNC
        # (_arm_start), remove what is left.
        if self.realtime:
            self._move_to(q0)
            self._wait_near(q0, stop)
        # the new conditions after the move: a payload change then meets the hold for the few
        # cycles before the trial, not for the whole move
        self.ask(
            self.keys.emulator_cmd,
            m.SetScenario(payload=payload, disturbance=dist, friction=fric),
            m.EmulatorReply,
        )
        if self.realtime:  # a start SYNCs ahead needs the drives' settings read again (controller)
            self._poll_until(
                lambda st: st.settings_read,
                "the drives' settings were not read again after the last trial",
                stop,
            )
            return
        self.ask(self.keys.emulator_cmd, m.Reset(q=q0, qd=qd0), m.EmulatorReply)

    def _start_state(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(q, q') of every trial's start."""
        state = [float(x) for x in initial_state(self.scenario)]
        n = self.scenario.n
        return tuple(state[:n]), tuple(state[n:])

    def _move_to(self, q: tuple[float, ...]) -> None:
        """Ask for a joint move; a controller that has just stopped on a fault refuses it, which
        is that fault's to report."""
        try:
            self.ask(self.keys.controller_cmd, m.MoveTo(q=q), m.ControllerReply)
        except RunAbortedError as exc:
            self._refused_by_a_stop(exc, None)

    def _refused_by_a_stop(self, exc: RunAbortedError, status: m.ControllerStatus | None) -> NoReturn:
        """A command refused: by a controller that has stopped the drives (a fault while it moved
        or held the arm), it is that fault's, to attribute and recover from as one; else exc."""
        st = status if status is not None and status.mode == Mode.STOPPED else self._status()
        if st.mode == Mode.STOPPED:
            raise ControllerStoppedError(f"controller stopped: {st.abort_reason}", st) from exc
        raise exc

    def _inject(self, i: int, attempt: int) -> None:
        """The faults Options.silences asks for, on an iteration's first attempt that runs (after
        the reset, which clears them): an attempt not started (_arm_start) does not count."""
        first = not any((i, a) in self.attempts for a in range(attempt))
        for f in self.options.silences:
            if f.iteration == i and first:
                if not self.use_emulator:
                    self.say(f"iteration {i}: no emulator to inject a silence into", "warning")
                    continue
                self.ask(
                    self.keys.emulator_cmd,
                    m.InjectFaults(silence_at=f.at, silence_syncs=f.syncs),
                    m.EmulatorReply,
                )
                self.say(f"iteration {i}: the emulated drives go silent for {f.syncs} SYNCs from SYNC {f.at}")

    def _trial(self, i: int, attempt: int, stop: threading.Event) -> m.IterationSummary | str:
        """The trial's summary; or, realtime with an emulator, why its start could not be made
        exact, where it was then not started (nothing ran, nothing was learned)."""
        c, s = self.controller, self.scenario
        kp, kd = c.gains(i, s.gains)
        alpha, lp, ld = c.learning_gains(i, s.gains)
        start = m.StartIteration(
            iteration=i, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld, lead=c.lead, attempt=attempt
        )
        armed: tuple[int, int] | None = None
        if self.realtime and self.use_emulator:
            picked = self._arm_start(i, attempt, start)
            if isinstance(picked, str):
                return picked
            armed = picked
        else:
            self._inject(i, attempt)
            self.intake.started(i, attempt)  # its samples may come before the reply
            try:
                self.ask(self.keys.controller_cmd, start, m.ControllerReply)
            except RunAbortedError as exc:
                self._refused_by_a_stop(exc, None)
        self._awaited = (i, attempt)
        timeout = (SUMMARY_WAIT + SUMMARY_WAIT_PER_S * s.trial.duration) * self.options.summary_wait_scale
        self.wait(lambda: (i, attempt) in self.attempts, timeout, stop, f"the summary of iteration {i}")
        r = self.attempts[i, attempt]
        if armed is not None and not r.aborted:
            self._check_reset_took(i, *armed)
        return r

    def _arm_start(self, i: int, attempt: int, start: m.StartIteration) -> tuple[int, int] | str:
        """Realtime with an emulator: the trial started at a SYNC start_ahead SYNCs after the
        controller's last, once the emulator's reset is armed for it (so no trial runs without
        it); that SYNC's count and counter. Why not, where the emulator refused the reset or the
        controller the start (the reset then cancelled): a start not made, to try again."""
        ahead = self.options.start_ahead
        # The emulator's count first, then the controller's: the SYNC picked is then at least
        # `ahead` past what the emulator had counted, so by the time it has counted HORIZON more
        # than that, the SYNC, if passed, may be a whole counter cycle gone. Reset.arm_by is that
        # bound: the emulator refuses past it rather than take the counter for its next cycle.
        # The controller judges the same SYNC by its count of SYNCs sent, which never laps.
        emulator = self.ask(self.keys.emulator_cmd, m.GetStatus(), m.EmulatorReply).status
        controller = self._status()
        if emulator is None or controller is None:
            raise RunAbortedError("the emulator or the controller answered a status request without one")
        at = controller.cycles + ahead
        counter = sync.after(controller.sync_counter, ahead)
        q0, qd0 = self._start_state()
        reset = m.Reset(q=q0, qd=qd0, at_sync=counter, arm_by=emulator.sync_count + ahead + sync.HORIZON)
        # at once, not after logging what arrived meanwhile: the start has `ahead` SYNCs to come
        reply: m.EmulatorReply = self._query(self.keys.emulator_cmd, reset, m.EmulatorReply, 10.0, True)
        if not reply.ok:
            return f"the emulator refused the reset for SYNC {at} (counter {counter}): {reply.error}"
        self._inject(i, attempt)  # after the reset is armed, which clears an injection not reached
        self.intake.started(i, attempt)  # its samples may come before the reply
        cmd = msgspec.structs.replace(start, at_sync=at)
        answer: m.ControllerReply = self._query(self.keys.controller_cmd, cmd, m.ControllerReply, 10.0, True)
        if answer.ok:
            return at, counter
        # Cancelled, not left for the retry's reset to replace: the retry moves the arm first,
        # and a reset taking effect under that move would jump it.
        self.ask(self.keys.emulator_cmd, m.CancelReset(), m.EmulatorReply)
        held = answer.status.cycles if answer.status is not None else None
        if held is None or held < at:  # refused for another cause than its SYNC having passed
            self._refused_by_a_stop(
                RunAbortedError(f"{self.keys.controller_cmd} refused StartIteration: {answer.error}"),
                answer.status,
            )
        return f"the controller refused the start: {answer.error}"

    def _check_reset_took(self, i: int, at: int, counter: int) -> None:
        """A trial completed from a start at SYNC `at`: the emulator's reset took effect there.
        The controller ends a trial whose first SYNC a drive did not answer, so this holds unless
        something broke the exchange itself; the run then stops rather than go on from numbers
        that are not an undisturbed run's."""
        st = self.ask(self.keys.emulator_cmd, m.GetStatus(), m.EmulatorReply).status
        if st is not None and not st.reset_armed and not st.reset_missed and st.reset_at == counter:
            return
        seen = "no status" if st is None else (st.reset_missed or f"it took effect at counter {st.reset_at}")
        raise RunAbortedError(
            f"iteration {i} was learned from a start that was not exact: the emulator's reset for "
            f"SYNC {at} (counter {counter}) did not take effect there ({seen})"
        )

    def _emulator_timing(self) -> m.EmulatorTiming | None:
        if not self.use_emulator:
            return None
        reply: m.EmulatorReply = self.ask(self.keys.emulator_cmd, m.GetStatus(), m.EmulatorReply)
        return reply.status.loop_timing if reply.status is not None else None

    def _print_row(self, r: m.IterationSummary, emulator: m.EmulatorTiming | None) -> None:
        tm = r.timing
        late_rpdo = str(emulator.late_rpdo) if emulator is not None else "-"
        floor = f"{tm.canary_p99:.0f}" if tm.canary_p99 else "-"
        errors = error_columns(self.arm.axis_names)
        worst = [max((r.max_e[i] for i in idx), default=0.0) for _, idx in errors]
        rms = [max((r.rms_e[i] for i in idx), default=0.0) for _, idx in errors]
        kp = f"{r.kp[0]:g}" if r.kp else "-"
        force = f"{r.max_F[0]:.2f}" if r.max_F else "-"
        timing = (f"{tm.period_error_p99:.0f}", floor, tm.late_cycles, tm.missed_tpdo, late_rpdo)
        cells = (
            r.iteration,
            r.attempt + 1,
            kp,
            *(f"{v:.4f}" for v in worst),
            *(f"{v:.5f}" for v in rms),
            force,
            *timing,
        )
        line = " ".join(f"{v!s:>{w}}" for v, (_, w) in zip(cells, self.table, strict=True))
        if tm.buses:  # several buses: each one's period error and missed TPDOs
            line += "  " + "; ".join(
                f"bus {b.bus}: p99 {b.period_error_p99:.0f} us, {b.missed_tpdo} missed" for b in tm.buses
            )
        if not self.options.quiet:
            print(line + (f"  ABORTED: {r.reason}" if r.aborted else ""), flush=True)
        self.log.log("warning" if r.aborted else "info", f"iteration {r.iteration}: " + line.strip())

    def _attribute(
        self,
        iteration: int | None,
        attempt: int,
        reason: str,
        fault: str,
        fault_ns: int,
        incidents: list[m.TimingIncident],
        boot: str,
        rig_time: float,
        emulator: m.EmulatorTiming | None,
        trial: m.TimingStats | None = None,
        foreign_recent: tuple[int, int] = (0, 0),
    ) -> Retry:
        """Whether a fault is worth another attempt, and what caused it: what the aborted trial
        counted itself (the controller's late cycles, the foreign frames on the bus), then the
        controller's incidents and, from the same machine, the emulator's, around the fault."""
        if fault not in RETRIED_FAULTS and fault not in STALL_RETRIED_FAULTS:
            return Retry(iteration, attempt, reason, "", "")
        seen = list(incidents)
        reporting = ["controller"]
        if emulator is not None and emulator.boot_id == boot:
            reporting.append("emulator")
            seen += emulator.incidents
        counted = {"controller": trial.late_cycles} if trial is not None else {}
        # over the trial, or beside its end where a burst came there; outside a trial, before
        # the fault (foreign_recent: frames, cycles)
        foreign = foreign_recent[0] / max(foreign_recent[1], 1)
        if trial is not None:
            foreign = max(
                trial.foreign_frames / max(trial.cycles, 1),
                trial.foreign_recent / max(trial.foreign_recent_cycles, 1),
            )
        a = attribute(
            fault_ns,
            from_messages(seen),
            reporting,
            to_rig_time=rig_time,
            counted=counted,
            foreign_per_period=foreign,
        )
        if fault in STALL_RETRIED_FAULTS and a.cause != MACHINE:
            return Retry(iteration, attempt, reason, "", "")
        return Retry(iteration, attempt, reason, a.cause, a.text)

    def _stopped_retry(self, iteration: int | None, attempt: int, exc: ControllerStoppedError) -> Retry:
        """_attribute of the fault that stopped the controller outside a trial."""
        st = exc.status
        return self._attribute(
            iteration,
            attempt,
            st.abort_reason or str(exc),
            st.fault,
            st.fault_ns,
            st.incidents,
            st.boot_id,
            st.rig_time,
            self._emulator_timing(),
            foreign_recent=(st.foreign_recent, st.foreign_recent_cycles),
        )

    def _recover(self, stop: threading.Event) -> None:
        """What an engineer does after a fault: the arm back at rest at the start (the emulator's
        reset, where there is one: a quick-stopped arm falls), fault reset and enable, hold."""
        if self.use_emulator:
            q0, _ = self._start_state()
            if not self.realtime:
                # the hold must settle (below), which it cannot while the disturbance shakes the
                # arm; the iteration's conditions come back with its start (_prepare_start)
                self.ask(self.keys.emulator_cmd, m.SetScenario(disturbance=False), m.EmulatorReply)
            self.ask(self.keys.emulator_cmd, m.Reset(q=q0), m.EmulatorReply)
        self.ask(self.keys.controller_cmd, m.Enable(), m.ControllerReply)
        # In lockstep the hold cycles only until it has settled: a reset while it still cycles
        # would not be the exact start the next trial needs.
        held = "the drives were not enabled and holding"
        self._poll_until(lambda st: st.mode == Mode.HOLD and (self.realtime or st.settled), held, stop)

    def _status(self) -> m.ControllerStatus:
        status: m.ControllerStatus = self.ask(
            self.keys.controller_cmd, m.GetStatus(), m.ControllerReply
        ).status
        return status

    def _wait_settled(self, stop: threading.Event) -> None:
        """Until the controller reports the arm settled at its hold target (its own check)."""
        self._poll_until(
            lambda st: st.settled,
            "the arm did not settle at the start state",
            stop,
            "the controller's settle check; `rig controller --settle RAD RAD_PER_S` sets it",
        )

    def _wait_near(self, q: tuple[float, ...], stop: threading.Event) -> None:
        """Until the arm is within Options.reset_near of q, at rest."""
        dq, dqd = self.options.reset_near

        def near(st: m.ControllerStatus) -> bool:
            return all(abs(a - b) < dq for a, b in zip(st.q, q, strict=True)) and all(
                abs(v) < dqd for v in st.qd
            )

        self._poll_until(near, f"the arm did not come within {dq:g} rad of the start", stop)

    def _poll_until(
        self,
        done: Callable[[m.ControllerStatus], bool],
        what: str,
        stop: threading.Event,
        hint: str = "",
        timeout: float | None = None,
    ) -> None:
        """Poll the controller's status until done, for timeout seconds (Options.settle_timeout).
        In lockstep the arm moves by the rig's time, which a loaded machine slows: the timeout is
        then of rig time, and of wall time only while the rig's time stands still."""
        timeout = self.options.settle_timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        first_rig_time: float | None = None
        last_rig_time = -1.0
        while True:
            st = self._status()
            if done(st):
                return
            if st.mode == Mode.STOPPED:
                raise ControllerStoppedError(f"controller stopped: {st.abort_reason}", st)
            over = ""
            if not self.realtime:
                first_rig_time = st.rig_time if first_rig_time is None else first_rig_time
                if st.rig_time != last_rig_time:
                    last_rig_time = st.rig_time
                    deadline = time.monotonic() + timeout
                if st.rig_time - first_rig_time > timeout:
                    over = f"{what} within {timeout:g} s of rig time"
            if time.monotonic() > deadline:
                over = f"{what} within {timeout:g} s"
            if over:
                at = ", ".join(f"{v:.4f}" for v in st.q)
                speed = ", ".join(f"{v:.3f}" for v in st.qd)
                raise RunAbortedError(
                    f"{over} (last q = ({at}) rad, q' = ({speed}) rad/s{'; ' + hint if hint else ''})"
                )
            if stop.is_set():
                raise RunAbortedError("stopped by signal")
            self.pump()
            time.sleep(0.05)

    def _write_metadata(self) -> None:
        cfg = msgspec.json.decode(msgspec.json.encode(self.scenario))
        self.log.metadata(
            "rig",
            {
                "version": __version__,
                "rig_id": self.keys.rig_id,
                "controller": self.controller.name,
                "scenario": self.scenario.name,
            },
        )
        self.log.metadata("scenario", {"json": json.dumps(cfg)})
        self.log.metadata("shape", shape_metadata(self.arm))
        arm = self.arm
        names = self.scenario.joint_names
        layout = foxglove_layout.layout_text(arm.description, arm.axis_names, names, arm.reach())
        self.log.attach("foxglove-layout.json", "application/json", layout.encode())
        try:
            layout_path(self.out).write_text(layout)
        except OSError as exc:  # the run file has it too
            self.say(f"the Foxglove layout was not written beside the run: {exc.strerror or exc}", "warning")
        self.log.metadata(
            "controller", {"json": json.dumps(msgspec.json.decode(msgspec.json.encode(self.controller)))}
        )
        if self.scenario_text:
            self.log.attach("scenario.toml", "application/toml", self.scenario_text)

    def close(self) -> str | None:
        """Undeclare, finish the file; why it could not be finished, if it could not."""
        for x in (self._all, self._alive, self._token):
            with contextlib.suppress(Exception):
                if x is not None:
                    x.undeclare()
        if foreign := self.intake.report():
            with contextlib.suppress(Exception):  # the counts are in the output too
                self.log.metadata("foreign messages", {str(i): line for i, line in enumerate(foreign)})
        if lost := self.intake.losses():
            for line in lost:
                self.say(line, "warning")
            with contextlib.suppress(Exception):
                self.log.metadata("lost messages", {str(i): line for i, line in enumerate(lost)})
        return self.log.close()


def results(scenario: Scenario, summaries: list[m.IterationSummary]) -> list[IterationResult]:
    """Summaries as the tables' IterationResults."""
    out = []
    for r in summaries:
        payload, dist, _ = conditions(scenario, r.iteration)
        out.append(
            IterationResult(
                iteration=r.iteration,
                kp=r.kp,
                kd=r.kd,
                payload=payload,
                disturbance=dist,
                status="aborted" if r.aborted else "completed",
                diverged_at=None,
                max_e=r.max_e,
                rms_e=r.rms_e,
                max_F=r.max_F,
                max_tau=r.max_tau,
            )
        )
    return out


def layout_path(out: Path) -> Path:
    """Where a run's Foxglove layout goes: beside its file."""
    return out.with_suffix(".layout.json")


def configure(scenario: Scenario) -> m.Configure:
    """The trial every iteration repeats, as the controller is told it."""
    t = scenario.trial
    c = t.trajectory
    orientation = arm_model(scenario).target_rotvec()
    return m.Configure(
        duration=t.duration,
        center=c.center,
        radius=c.radius,
        angular_frequency=c.angular_frequency,
        phase=c.phase,
        normal=c.normal,
        orientation=orientation,
    )


def shape_metadata(arm: ArmModel) -> dict[str, str]:
    """The run's shape, as the file's metadata has it (MCAP metadata values are strings)."""
    return {
        "joints": str(arm.n),
        "axes": str(arm.m),
        "joint_names": json.dumps(list(arm.scenario.joint_names)),
        "axis_names": json.dumps(list(arm.axis_names)),
        "arm": arm.description.name,
        "task_frame": arm.frame,
    }


def print_tables(scenario: Scenario, name: str, summaries: list[m.IterationSummary]) -> None:
    paper, shape = scenario.arm.model == "planar2", (scenario.n, scenario.m)
    run = report.ControllerRun(name, results(scenario, summaries), paper, shape, scenario.task.axes)
    print(report.text([run], scenario.iterations.report))
    if paper:
        print(paper_conditions(scenario))


def paper_conditions(scenario: Scenario) -> str:
    """Why the rig's tables differ from the paper's, and how to run it under the paper's conditions."""
    # what the drives apply at most: 0x6072 (per mille of rated torque) x 0x6076, through each
    # joint's gear and efficiency
    limits = ", ".join(
        f"{j.max_torque_permille / 1e3 * j.rated_torque * j.emulated_gear_ratio * j.efficiency:g}"
        for j in scenario.joints
    )
    rated = ", ".join(f"{j.rated_torque:g}" for j in scenario.joints)
    return (
        f"Beside the paper: the rig's drives act one period after the sample they answer (CiA 402) "
        f"and saturate at their maximum torque, 0x6072 ({limits} N m at the joints; rated torque "
        f"{rated} N m); the paper's loop does neither. "
        f"`rig up --timing ideal --set 'drives.rated_torque=[1000,1000]'` runs the rig under its conditions."
    )


def late_lines(summaries: list[m.IterationSummary]) -> list[str]:
    """Realtime: the tables' trials that had periods late by over 0.5 ms or overrun. Each such
    period moves the samples after it against the law's reference (docs/realtime.md: one 1.5 ms
    stop a trial moved rms e by up to 1.8x), yet a trial under --max-late is learned from: said
    beside the numbers, not left to the file. Nothing for lockstep, which has no deadlines."""
    timed = [s for s in summaries if s.clock == Clock.REALTIME and not s.aborted]
    if not timed:
        return []
    late = [s for s in timed if s.timing.late_cycles]
    if not late:
        return ["late periods: none in the tables' trials"]
    each = ", ".join(
        f"iteration {s.iteration}: {s.timing.late_cycles} ({s.timing.late_cycles / max(1, s.samples):.2%})"
        for s in late
    )
    return [
        f"late periods (over {LATE_NS / 1e6:.1f} ms late or overrun) in {len(late)} of the tables' "
        f"{len(timed)} trials: {each}; their numbers are not an undisturbed trial's (--max-late "
        "0.001 tries such trials again)"
    ]


def retry_lines(retries: list[Retry]) -> list[str]:
    """What the tables' iterations went through: each retry and its cause, and the counts."""
    if not retries:
        return ["retries: none"]
    causes = ("machine", "own", "foreign", "unattributed", START)
    by = {c: sum(1 for r in retries if r.cause == c) for c in causes}
    its = {r.iteration for r in retries if r.iteration is not None}
    bring_up = " and the bring-up" if any(r.iteration is None for r in retries) else ""
    lines = [
        f"retries: {len(retries)} in {len(its)} iteration(s){bring_up} (machine stall {by['machine']}, "
        f"the rig's own {by['own']}, foreign traffic {by['foreign']}, "
        f"unattributed {by['unattributed']}, not an exact start {by[START]})"
    ]
    for r in retries:
        where = "bring-up" if r.iteration is None else f"iteration {r.iteration}"
        lines.append(f"  {where}, attempt {r.attempt + 1}: {r.reason} -- {r.text}")
    return lines
