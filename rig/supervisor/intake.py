"""What arrives on rig/<id>/**, judged before any of it counts as the run's: pure code.

A message becomes the run's (written to its file, shown in its tables) only if

1. it is on one of the rig's channels (rig.channels) and decodes strictly to its Struct, within
   bounds: its size, its rig time (a time the run's file can hold), its counts, the length of
   its lists and texts, and of its vectors (the arm's joints for joint-space fields, one task
   dimension for task-space fields: generic over the arm, never assuming two);
2. it comes from the process this run claimed: Zenoh's source information on the put names the
   publisher that process named in its replies (rig.runtime.ownership.Provenance), and per key
   the source's sequence numbers run on (on a channel whose messages supersede each other, a
   status, they may skip ahead: counted as lost in transit; never repeat or go back);
3. it agrees with the rest: a trial's samples run on (sample `seq` across the run, `k` within a
   trial), and a trial's summary has the counts and the metrics its samples give, recomputed
   here as the controller computes them (rig.control.trace.trial_metrics: max |e|, sqrt(sum e^2 /
   n), max |F|, max |tau| per axis, summed in sample order). The same IEEE operations in the same
   order give the same bits, so they are compared exactly.

A message that fails 1 or 2 is foreign: counted by reason and named, never the run's (`Rejected`).
One that fails 3 cannot be told from the run's own (a forger who copied the source information,
or a message lost): the run stops naming it (`TelemetryMismatchError`).

Zenoh leaves the source information to the sender: against a peer that copies it, 2 holds only
under authentication (rig.runtime.identity), and 3 is what catches forged samples and summaries.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import msgspec

from rig import messages as m
from rig.channels import BY_SUFFIX, CONTROLLER_SAMPLE
from rig.errors import RigError

#: the largest message of the rig's is a status with a few incidents, well under this
MAX_PAYLOAD = 1 << 16
#: rig time, s: ~31 years of cycles, far inside the run file's log times (u64 ns)
MAX_RIG_TIME = 1e9
#: counts and indices: integers a float holds exactly
MAX_COUNT = 1 << 53
MAX_ITEMS = 1024  # a list's entries (incidents, drives, tallies)
MAX_TEXT = 4096  # characters of a text (an event, a reason)
#: messages kept while the processes are still to be claimed (their status, their bring-up events)
MAX_PENDING = 4096
#: the fields that are vectors over the joints, and over the task's axes
JOINT_FIELDS = frozenset({"q", "qd", "tau", "max_tau", "nodes"})
TASK_FIELDS = frozenset({"x", "xd", "e", "ed", "F", "H", "kp", "kd", "max_e", "rms_e", "max_F"})
TIME_FIELDS = frozenset({"rig_time", "t"})
#: integer fields that count or index and are never negative
COUNT_FIELDS = frozenset(
    {
        "seq",
        "k",
        "samples",
        "cycles",
        "syncs",
        "attempt",
        "late_rpdo",
        "frames_in",
        "frames_out",
        "count",
        "late_cycles",
        "missed_tpdo",
        "missed_tpdo_in_stalls",
        "fault_ns",
        "at_ns",
    }
)


class TelemetryMismatchError(RigError):
    """What the rig's processes said does not agree with itself: the run cannot be believed."""


@dataclass(frozen=True)
class Rejected:
    """A message that is not the run's, and why."""

    suffix: str
    reason: str
    size: int


def decode(suffix: str, payload: bytes, joints: int, task_axes: int) -> msgspec.Struct:
    """The message on rig/<id>/<suffix> as its Struct, within bounds; raises ValueError saying
    what is wrong."""
    channel = BY_SUFFIX.get(suffix)
    if channel is None:
        raise ValueError("not a channel of the rig")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"{len(payload)} bytes, more than {MAX_PAYLOAD}")
    try:
        msg = msgspec.json.decode(payload, type=channel.struct)
    except msgspec.ValidationError as exc:
        raise ValueError(f"not a {channel.struct.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise ValueError(f"not JSON: {exc}") from None
    if (why := out_of_range(msg, joints, task_axes)) is not None:
        raise ValueError(f"out of range: {why}")
    return msg


def out_of_range(msg: msgspec.Struct, joints: int, task_axes: int) -> str | None:
    """The first value of `msg` (nested Structs and lists included) outside the rig's bounds."""
    for name, value in _fields(msg):
        if isinstance(value, bool) or value is None:
            continue
        if isinstance(value, float):
            if not math.isfinite(value):
                return f"{name} = {value}"
            if name in TIME_FIELDS and not 0.0 <= value <= MAX_RIG_TIME:
                return f"{name} = {value:g} s (a rig time is 0..{MAX_RIG_TIME:g} s)"
        elif isinstance(value, int):
            if abs(value) > MAX_COUNT or (name in COUNT_FIELDS and value < 0):
                return f"{name} = {value}"
        elif isinstance(value, str):
            if len(value) > MAX_TEXT:
                return f"{name}: a text of {len(value)} characters"
        elif isinstance(value, tuple | list):
            if name in JOINT_FIELDS and len(value) != joints:
                return f"{name} has {len(value)} values for {joints} joints"
            if name in TASK_FIELDS and len(value) != task_axes:
                return f"{name} has {len(value)} values for {task_axes} task axes"
            if len(value) > MAX_ITEMS:
                return f"{name}: {len(value)} entries"
    return None


def _fields(msg: msgspec.Struct, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(name, value) of every field, nested Structs and lists' items included (a list's items
    after the list itself, under its name)."""
    for name in msg.__struct_fields__:
        value = getattr(msg, name)
        yield name, value
        items = value if isinstance(value, tuple | list) else (value,)
        for item in items:
            if isinstance(item, msgspec.Struct):
                yield from _fields(item)
            elif isinstance(value, tuple | list):
                yield name, item


@dataclass
class TrialCheck:
    """A trial's samples as they arrive, reduced as trial_metrics reduces them: generic over the
    number of axes, summed in sample order."""

    count: int = 0
    max_e: list[float] = field(default_factory=list)
    sum_e2: list[float] = field(default_factory=list)
    max_F: list[float] = field(default_factory=list)
    max_tau: list[float] = field(default_factory=list)

    def add(self, s: m.ControllerSample) -> str | None:
        """One sample; why it does not run on, if it does not."""
        if s.k != self.count:
            return f"sample k = {s.k} where k = {self.count} was next"
        if self.count == 0:
            self.max_e, self.sum_e2 = [0.0] * len(s.e), [0.0] * len(s.e)
            self.max_F, self.max_tau = [0.0] * len(s.F), [0.0] * len(s.tau)
        for j, e in enumerate(s.e):
            self.max_e[j] = max(self.max_e[j], abs(e))
            self.sum_e2[j] += e * e
        for j, f in enumerate(s.F):
            self.max_F[j] = max(self.max_F[j], abs(f))
        for j, t in enumerate(s.tau):
            self.max_tau[j] = max(self.max_tau[j], abs(t))
        self.count += 1
        return None

    def disagreement(self, summary: m.IterationSummary) -> str | None:
        """Where the summary differs from these samples, if it does."""
        if summary.samples != self.count:
            return f"it counts {summary.samples} samples, {self.count} arrived"
        if self.count == 0:
            zero = all(v == 0.0 for v in (*summary.max_e, *summary.rms_e, *summary.max_F, *summary.max_tau))
            return None if zero else "it has metrics for no sample"
        rms = [math.sqrt(s / self.count) for s in self.sum_e2]
        for name, told, found in (
            ("max|e|", summary.max_e, self.max_e),
            ("rms e", summary.rms_e, rms),
            ("max|F|", summary.max_F, self.max_F),
            ("max|tau|", summary.max_tau, self.max_tau),
        ):
            if list(told) != found:
                return f"{name} {_vec(told)} against {_vec(found)} from its samples"
        return None


def _vec(v: Any) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in v) + ")"


class Intake:
    def __init__(self, joints: int, task_axes: int) -> None:
        """joints, task_axes: the arm's (the lengths of joint- and task-space vectors)."""
        self.joints, self.task_axes = joints, task_axes
        #: the publisher each claimed process named (its telemetry's source)
        self.publishers: dict[str, str] = {}
        self._settled = False
        self._pending: deque[tuple[str, bytes, tuple[str, int] | None]] = deque()
        self.pending_dropped = 0
        #: the next source sequence number per key, per sample seq, per trial
        self._next_sn: dict[str, int] = {}
        self._next_seq: int | None = None
        self._trials: dict[tuple[int, int], TrialCheck] = {}
        self._summarised: set[tuple[int, int]] = set()
        self.foreign: Counter[tuple[str, str]] = Counter()
        #: messages of the run's own that never arrived, per key (superseding channels only)
        self.lost: Counter[str] = Counter()

    # --- provenance ---------------------------------------------------------------

    def claimed(self, process: str, publisher: str) -> list[tuple[str, bytes, tuple[str, int] | None]]:
        """The process is this run's, and its telemetry comes from `publisher` (a Zenoh id). Returns
        what of it waited for the claim, in order: to be judged now, before anything newer."""
        self.publishers[process] = publisher
        mine = [p for p in self._pending if p[0].split("/", 1)[0] == process]
        self._pending = deque(p for p in self._pending if p[0].split("/", 1)[0] != process)
        return mine

    def settle(self) -> list[tuple[str, bytes, tuple[str, int] | None]]:
        """Every process is claimed that will be: what waited for that, to be judged now."""
        self._settled = True
        out = list(self._pending)
        self._pending.clear()
        return out

    def started(self, iteration: int, attempt: int) -> None:
        """The run started this trial: its samples are expected from k = 0."""
        self._trials[iteration, attempt] = TrialCheck()

    def admit(
        self, suffix: str, payload: bytes, source: tuple[str, int] | None
    ) -> msgspec.Struct | Rejected | None:
        """The message as the run's, Rejected, or None while it waits for its process's claim.
        source: (Zenoh id, sequence number) of the put's source information, if it had any.
        Raises TelemetryMismatchError where the run's own telemetry does not agree with itself."""
        process = suffix.split("/", 1)[0]
        if suffix in BY_SUFFIX and process not in self.publishers and not self._settled:
            if len(self._pending) < MAX_PENDING:
                self._pending.append((suffix, payload, source))
            else:
                self.pending_dropped += 1
            return None
        try:
            msg = decode(suffix, payload, self.joints, self.task_axes)
        except ValueError as exc:
            return self._reject(suffix, str(exc), payload)
        publisher = self.publishers.get(process)
        if publisher is None:
            return self._reject(suffix, f"from a {process} this run did not claim", payload)
        if source is None:
            return self._reject(suffix, f"no source information: not the {process}'s publisher", payload)
        zid, sn = source
        if zid != publisher:
            return self._reject(suffix, f"from {zid}, not the {process}'s publisher {publisher}", payload)
        expected = self._next_sn.get(suffix)
        if expected is not None and sn > expected and BY_SUFFIX[suffix].superseding:
            self.lost[suffix] += sn - expected
        elif expected is not None and sn != expected:
            raise TelemetryMismatchError(
                f"{suffix}: the {process}'s messages do not run on (source sequence number {sn} where "
                f"{expected} was next): another peer publishes with its source information, or messages "
                "were lost"
            )
        self._next_sn[suffix] = sn + 1
        if isinstance(msg, m.ControllerSample):
            return self._sample(msg, payload)
        return msg

    def _reject(self, suffix: str, reason: str, payload: bytes) -> Rejected:
        self.foreign[suffix, reason.split(":", 1)[0]] += 1
        return Rejected(suffix, reason, len(payload))

    # --- cross-checks ----------------------------------------------------------------

    def _sample(self, s: m.ControllerSample, payload: bytes) -> m.ControllerSample | Rejected:
        if self._next_seq is not None and s.seq != self._next_seq:
            raise TelemetryMismatchError(
                f"the controller's samples do not run on: seq {s.seq} where {self._next_seq} was next "
                "(a sample forged, duplicated or lost)"
            )
        self._next_seq = s.seq + 1
        trial = (s.iteration, s.attempt)
        check = self._trials.get(trial)
        if check is None:
            return self._reject(
                CONTROLLER_SAMPLE.suffix, "a sample of a trial this run did not start", payload
            )
        which = f"iteration {s.iteration} (attempt {s.attempt + 1})"
        if trial in self._summarised:
            raise TelemetryMismatchError(f"a sample of {which} after its summary")
        if (why := check.add(s)) is not None:
            raise TelemetryMismatchError(f"{which}: {why}")
        return s

    def check_summary(self, summary: m.IterationSummary) -> None:
        """The summary of a trial this run started agrees with the samples that arrived for it
        (raises TelemetryMismatchError naming the difference)."""
        trial = (summary.iteration, summary.attempt)
        check = self._trials.get(trial, TrialCheck())
        self._summarised.add(trial)
        if (why := check.disagreement(summary)) is not None:
            which = f"iteration {summary.iteration} (attempt {summary.attempt + 1})"
            raise TelemetryMismatchError(f"the summary of {which} disagrees with its samples: {why}")

    def report(self) -> list[str]:
        """The foreign messages, counted by key and reason (for the run's end and its file)."""
        lines = [f"{n} on {suffix}: {reason}" for (suffix, reason), n in sorted(self.foreign.items())]
        if self.pending_dropped:
            lines.append(f"{self.pending_dropped} before the processes were claimed: not kept")
        return lines

    def losses(self) -> list[str]:
        """The run's own messages lost in transit, by key (for the run's end and its file)."""
        return [
            f"{n} {'message' if n == 1 else 'messages'} of {suffix} lost in transit, each superseded "
            "by the next"
            for suffix, n in sorted(self.lost.items())
        ]
