"""The supervisor: runs the experiment over Zenoh and logs it to MCAP.

For each iteration: gains from the schedule (the core's code), the
iteration's payload and disturbance to the emulator, the arm to its start
state (the emulator's reset when there is one; else a joint-space move by the
controller with a settle check, as a real rig needs), the trial, its summary.
Everything the rig publishes is written to the run's MCAP file as received.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from rig import __version__, shell
from rig import messages as m
from rig.config import ResolvedController, Scenario
from rig.offline import report
from rig.offline.inputs import initial_state
from rig.offline.results import IterationResult
from rig.supervisor.mcap_log import RunLog
from rig.zenoh_session import Keys


class RunAbortedError(RuntimeError):
    pass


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
    #: lower the supervisor's CPU priority when the rig runs in realtime
    background_in_realtime: bool = True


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
    ) -> None:
        self.session = session
        self.keys = keys
        self.scenario = scenario
        self.controller = controller
        self.options = options or Options()
        self.out = out
        self.log = RunLog(out, scenario.arm.link_lengths)
        self.scenario_text = scenario_text
        self.present: set[str] = set()
        self.lost: list[str] = []
        self.summaries: dict[int, m.IterationSummary] = {}
        prefix = f"rig/{keys.rig_id}/"
        self._prefix = prefix
        self._all = session.declare_subscriber(prefix + "**", zenoh.handlers.FifoChannel(1 << 20))
        self._alive = session.liveliness().declare_subscriber(
            keys.alive_all, zenoh.handlers.FifoChannel(256), history=True
        )
        self._token = session.liveliness().declare_token(keys.alive("supervisor"))

    # --- plumbing ----------------------------------------------------------------

    def say(self, text: str, level: str = "info") -> None:
        self.log.log(level, text)
        if not self.options.quiet or level != "info":
            print(text, file=sys.stderr if level == "error" else sys.stdout, flush=True)

    def pump(self) -> int:
        """Write what has arrived to the log; track summaries and who is alive."""
        n = 0
        while (s := self._all.try_recv()) is not None:
            key = str(s.key_expr)
            suffix = key[len(self._prefix) :]
            payload = s.payload.to_bytes()
            self.log.record(suffix, payload)
            if suffix == "controller/iteration":
                summary = msgspec.json.decode(payload, type=m.IterationSummary)
                self.summaries[summary.iteration] = summary
                self.log.paths(summary.iteration)
            n += 1
        while (a := self._alive.try_recv()) is not None:
            who = str(a.key_expr).rsplit("/", 1)[-1]
            if a.kind == zenoh.SampleKind.PUT:
                self.present.add(who)
            elif who in self.present:
                self.present.discard(who)
                self.lost.append(who)
                self.say(f"{who} disappeared (its liveliness token is gone)", "error")
        return n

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

    def ask(self, key: str, cmd: msgspec.Struct, kind: type, timeout: float = 10.0) -> Any:
        self.pump()
        for r in self.session.get(key, payload=m.encode(cmd), timeout=timeout):
            if r.ok is None:
                err = r.err.payload.to_string() if r.err is not None else "no reply"
                raise RunAbortedError(f"{key}: {err}")
            reply: Any = msgspec.json.decode(r.ok.payload.to_bytes(), type=kind)
            if not reply.ok:
                raise RunAbortedError(f"{key} refused {type(cmd).__name__}: {reply.error}")
            return reply
        raise RunAbortedError(f"no answer on {key} within {timeout:g} s")

    # --- the run --------------------------------------------------------------------

    def run(self, stop: threading.Event) -> list[m.IterationSummary]:
        s, c = self.scenario, self.controller
        self._write_metadata()
        self.log.geometry()
        self.wait(
            lambda: "controller" in self.present, self.options.wait_for_processes, stop, "the controller"
        )
        use_emulator = self.options.use_emulator == "yes"
        if self.options.use_emulator == "auto":
            deadline = time.monotonic() + 3.0
            while "emulator" not in self.present and time.monotonic() < deadline:
                self.pump()
                time.sleep(0.01)
            use_emulator = "emulator" in self.present
        elif use_emulator:
            self.wait(
                lambda: "emulator" in self.present, self.options.wait_for_processes, stop, "the emulator"
            )
        self.say(
            f"run: {c.name} on scenario {s.name!r}, iterations {s.first_iteration}..{s.iterations.last}, "
            f"start by {'emulator reset' if use_emulator else 'return-to-start move'}; log {self.out}"
        )
        t = s.trial
        ask = self.ask
        ask(
            self.keys.controller_cmd,
            m.Configure(
                duration=t.duration,
                center=t.trajectory.center,
                radius=t.trajectory.radius,
                angular_frequency=t.trajectory.angular_frequency,
                phase=t.trajectory.phase,
            ),
            m.ControllerReply,
        )
        q0 = [float(x) for x in initial_state(s)]
        realtime = self._status().clock == "realtime"
        if realtime and self.options.background_in_realtime:
            # the log can wait; the controller's and emulator's cycles cannot (measured on a
            # 2-core VM, realtime runs of 7 iterations: 6 of 8 completed with this, 0 of 4 without)
            self.say(f"realtime: the supervisor steps back ({shell.background_priority()})")
        cols = ("iter", 4), ("K_p", 7), ("max|e1|", 8), ("max|e2|", 8), ("rms e1", 8), ("rms e2", 8)
        header = " ".join(f"{n:>{w}}" for n, w in (*cols, ("max|F1|", 9), ("p99 us", 7), ("late", 5)))
        if not self.options.quiet:
            print(header, flush=True)
        try:
            for i in s.iteration_numbers:
                payload, dist, fric = s.conditions(i)
                if use_emulator:
                    # In lockstep nothing moves between trials (no SYNC), so the reset alone
                    # gives an exact start. In realtime the controller holds the last trial's end
                    # pose all along: a reset alone would teleport the arm under that hold, and
                    # the PID's jump can fault a drive on joint speed. So move to the start
                    # first, then let the reset remove what is left.
                    if realtime:
                        ask(self.keys.controller_cmd, m.MoveTo(q=(q0[0], q0[1])), m.ControllerReply)
                        self._wait_near((q0[0], q0[1]), stop)
                    # the new conditions after the move: a payload change then meets the hold
                    # for the few cycles before the trial, not for the whole move
                    ask(
                        self.keys.emulator_cmd,
                        m.SetScenario(payload=payload, disturbance=dist, friction=fric),
                        m.EmulatorReply,
                    )
                    ask(self.keys.emulator_cmd, m.Reset(q=(q0[0], q0[1]), qd=(q0[2], q0[3])), m.EmulatorReply)
                else:
                    ask(self.keys.controller_cmd, m.MoveTo(q=(q0[0], q0[1])), m.ControllerReply)
                    self._wait_settled(stop)
                kp, kd = c.gains(i, s.gains)
                alpha, lp, ld = c.learning_gains(i, s.gains)
                ask(
                    self.keys.controller_cmd,
                    m.StartIteration(iteration=i, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld, lead=c.lead),
                    m.ControllerReply,
                )
                timeout = 30.0 + 20 * t.duration
                self.wait(lambda i=i: i in self.summaries, timeout, stop, f"the summary of iteration {i}")
                r = self.summaries[i]
                tm = r.timing
                line = (
                    f"{i:>4} {kp[0]:>7g} {r.max_e[0]:>8.4f} {r.max_e[1]:>8.4f} {r.rms_e[0]:>8.5f} "
                    f"{r.rms_e[1]:>8.5f} {r.max_F[0]:>9.2f} {tm.period_error_p99:>7.0f} {tm.late_cycles:>5}"
                )
                if not self.options.quiet:
                    print(line + (f"  ABORTED: {r.reason}" if r.aborted else ""), flush=True)
                self.log.log("warning" if r.aborted else "info", f"iteration {i}: " + line.strip())
                if r.aborted:
                    self.say(f"iteration {i} aborted: {r.reason}", "error")
                    if not self.options.continue_on_abort:
                        break
                    ask(self.keys.controller_cmd, m.Enable(), m.ControllerReply)
        except RunAbortedError as exc:
            self.say(f"run ended early: {exc}", "error")
            if "controller" not in self.lost:
                with contextlib.suppress(Exception):  # best effort while ending the run
                    self.session.get(
                        self.keys.controller_cmd, payload=m.encode(m.Abort(reason=str(exc))), timeout=2.0
                    )
        finally:
            deadline = time.monotonic() + 0.5  # the last messages in flight
            while time.monotonic() < deadline:
                if self.pump() == 0:
                    time.sleep(0.01)
        return [self.summaries[i] for i in sorted(self.summaries)]

    def _status(self) -> m.ControllerStatus:
        status: m.ControllerStatus = self.ask(
            self.keys.controller_cmd, m.GetStatus(), m.ControllerReply
        ).status
        return status

    def _wait_settled(self, stop: threading.Event) -> None:
        """Until the controller reports the arm settled at its hold target (its own check)."""
        self._poll_until(
            lambda st: st.settled,
            "settle at the start state",
            stop,
            "the controller's settle check; `rig controller --settle RAD RAD_PER_S` sets it",
        )

    def _wait_near(self, q: tuple[float, float], stop: threading.Event) -> None:
        """Until the arm is within Options.reset_near of q, at rest."""
        dq, dqd = self.options.reset_near

        def near(st: m.ControllerStatus) -> bool:
            return all(abs(a - b) < dq for a, b in zip(st.q, q, strict=True)) and all(
                abs(v) < dqd for v in st.qd
            )

        self._poll_until(near, f"come within {dq:g} rad of the start", stop)

    def _poll_until(
        self, done: Callable[[m.ControllerStatus], bool], what: str, stop: threading.Event, hint: str = ""
    ) -> None:
        deadline = time.monotonic() + self.options.settle_timeout
        while True:
            st = self._status()
            if done(st):
                return
            if st.mode == "stopped":
                raise RunAbortedError(
                    f"controller stopped while waiting for the arm to {what}: {st.abort_reason}"
                )
            if time.monotonic() > deadline:
                at = ", ".join(f"{v:.4f}" for v in st.q)
                speed = ", ".join(f"{v:.3f}" for v in st.qd)
                raise RunAbortedError(
                    f"arm did not {what} within {self.options.settle_timeout:g} s "
                    f"(last q = ({at}) rad, q' = ({speed}) rad/s{'; ' + hint if hint else ''})"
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
        self.log.metadata(
            "controller", {"json": json.dumps(msgspec.json.decode(msgspec.json.encode(self.controller)))}
        )
        if self.scenario_text:
            self.log.attach("scenario.toml", "application/toml", self.scenario_text)

    def close(self) -> None:
        for x in (self._all, self._alive, self._token):
            with contextlib.suppress(Exception):
                x.undeclare()
        self.log.close()


def results(scenario: Scenario, summaries: list[m.IterationSummary]) -> list[IterationResult]:
    """Summaries as the tables' IterationResults."""
    out = []
    for r in summaries:
        payload, dist, _ = scenario.conditions(r.iteration)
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


def print_tables(scenario: Scenario, name: str, summaries: list[m.IterationSummary]) -> None:
    run = report.ControllerRun(name, results(scenario, summaries))
    print(report.text([run], scenario.iterations.report))
