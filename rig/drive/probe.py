"""A dry run of the bring-up: what a drive is, and whether the rig could run with it.

SDO reads only: no write, no NMT command, no SYNC, no PDO, no heartbeat of our own, so the
power stage is never enabled. Each drive gets a list of findings, each of one kind:

- ok:      matches what the rig needs;
- write:   differs, and the rig would write its own value at bring-up;
- info:    a fact worth seeing (identity, units, the joint angle);
- warning: does not stop the rig, but look at it (an error in the history, a live drive);
- absent:  the drive lacks an object the rig can do without;
- problem: the rig cannot work with this; the text says why.

`probe` reads and judges (`ProbeReport`); `format_report` turns a report into text.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum

from rig.controller.bringup import CST_BIT, PROFILE_402, pdo_is_wanted, pdo_text, read_pdo
from rig.drive import emcy, nmt, pdo
from rig.drive.cia402 import PowerState, state_from_statusword
from rig.drive.frame import HEARTBEAT
from rig.drive.mapping import JointMapping, JointSettings, MappingError, resolve
from rig.drive.master import DriveError, Master, NoAnswerError, SdoAbortError
from rig.drive.objects import Obj
from rig.drive.od import MODE_CST, POLARITY_POSITION, POLARITY_VELOCITY, DataType
from rig.drive.sdo import AbortCode

#: how long the probe waits for each SDO answer, s
SDO_TIMEOUT = 0.5

U8, U16, U32, I8, I32 = (
    DataType.UNSIGNED8,
    DataType.UNSIGNED16,
    DataType.UNSIGNED32,
    DataType.INTEGER8,
    DataType.INTEGER32,
)
_ABSENT = (AbortCode.NO_OBJECT, AbortCode.NO_SUBINDEX)
#: a read for the checks: (index, sub, type) -> value, None where absent or refused
_Get = Callable[[Obj, int, DataType], "int | None"]
#: what each object the probe reads is to the rig; with its index, the topic of its findings
_TOPICS = {
    Obj.DEVICE_TYPE: "device type",
    Obj.ERROR_REGISTER: "error register",
    Obj.PRE_DEFINED_ERROR_FIELD: "error history",
    Obj.COMMUNICATION_CYCLE_PERIOD: "cycle period",
    Obj.CONSUMER_HEARTBEAT_TIME: "consumer heartbeat",
    Obj.PRODUCER_HEARTBEAT_TIME: "heartbeat",
    Obj.IDENTITY_OBJECT: "identity",
    Obj.ERROR_CODE: "error code",
    Obj.STATUSWORD: "statusword",
    Obj.MODES_OF_OPERATION_DISPLAY: "mode",
    Obj.POSITION_ACTUAL_VALUE: "position",
    Obj.MAX_TORQUE: "max torque",
    Obj.MOTOR_RATED_TORQUE: "rated torque",
    Obj.POLARITY: "polarity",
    Obj.POSITION_ENCODER_RESOLUTION: "encoder",
    Obj.GEAR_RATIO: "gear ratio",
    Obj.SUPPORTED_DRIVE_MODES: "modes",
}


def _topic(index: Obj) -> str:
    """The topic of the findings about an object, as the table shows it: "0x6502 modes"."""
    return f"{index.hex} {_TOPICS[index]}"


class Kind(Enum):
    OK = "ok"
    WRITE = "write"
    INFO = "info"
    WARNING = "warning"
    ABSENT = "absent"
    PROBLEM = "problem"


@dataclass(frozen=True)
class Finding:
    kind: Kind
    #: what it is about, e.g. "0x6502 modes"
    topic: str
    text: str


@dataclass(frozen=True)
class Expectation:
    """What the rig would use and write at bring-up, for one joint."""

    joint: JointSettings = JointSettings()
    #: control period, s (written to 0x1006)
    period: float = 0.001
    #: the drive's watchdog on the master's heartbeat (0x1016), ms; 0: none written
    consumer_heartbeat_ms: int = 500
    master_node: int = 127
    #: the scenario field the joint's gear ratio comes from (named in findings)
    gear_field: str = "drives.gear_ratio"


@dataclass
class DriveReport:
    node: int
    findings: list[Finding] = field(default_factory=list)
    #: False: the drive never answered
    answered: bool = True
    #: the joint angle (rad) its position maps to, where it could be worked out
    joint_angle: float | None = None
    mapping: JointMapping | None = None

    @property
    def problems(self) -> list[Finding]:
        return [f for f in self.findings if f.kind == Kind.PROBLEM]

    @property
    def ok(self) -> bool:
        return self.answered and not self.problems

    def add(self, kind: Kind, topic: str, text: str) -> None:
        self.findings.append(Finding(kind, topic, text))

    def about(self, topic: str) -> list[Finding]:
        return [f for f in self.findings if f.topic == topic]

    def of(self, kind: Kind) -> list[Finding]:
        return [f for f in self.findings if f.kind == kind]


@dataclass
class ProbeReport:
    drives: list[DriveReport]

    @property
    def ok(self) -> bool:
        """The rig could run with these drives."""
        return all(d.ok for d in self.drives)

    def reasons(self) -> list[str]:
        """Why not, one line per problem, naming the node."""
        return [f"node {d.node}: {f.topic}: {f.text}" for d in self.drives for f in d.problems]


class _GoneError(Exception):
    """The drive stopped answering in the middle of the probe."""


class _Reader:
    """SDO reads for one node: a value, or None where the drive lacks the object."""

    def __init__(self, master: Master, node: int, timeout: float) -> None:
        self.master, self.node, self.timeout = master, node, timeout

    def get(self, index: int, sub: int, dtype: DataType) -> int | None:
        try:
            return self.master.read(self.node, index, sub, dtype, timeout=self.timeout)
        except SdoAbortError as exc:
            if exc.code in _ABSENT:
                return None
            raise
        except NoAnswerError as exc:
            raise _GoneError(exc.reason) from None


def probe(
    master: Master, nodes: Sequence[int], expect: Sequence[Expectation], timeout: float = SDO_TIMEOUT
) -> ProbeReport:
    """Read each node (SDO uploads only) and judge it against what the rig needs."""
    if len(nodes) != len(expect):
        raise ValueError(f"{len(nodes)} nodes but {len(expect)} expectations")
    master.backlog.clear()
    return ProbeReport([probe_drive(master, n, e, timeout) for n, e in zip(nodes, expect, strict=True)])


def probe_drive(master: Master, node: int, expect: Expectation, timeout: float = SDO_TIMEOUT) -> DriveReport:
    r = DriveReport(node)
    read = _Reader(master, node, timeout)
    try:
        device_type = read.get(Obj.DEVICE_TYPE, 0, U32)
    except _GoneError:
        r.answered = False
        r.add(
            Kind.PROBLEM,
            _topic(Obj.DEVICE_TYPE),
            f"no answer to SDO within {timeout:g} s: is it powered, on this bus, at node id {node}?",
        )
        return r
    except DriveError as exc:
        r.add(Kind.PROBLEM, _topic(Obj.DEVICE_TYPE), exc.reason)
        return r
    try:
        _Judge(r, read, device_type, expect).all()
    except _GoneError as exc:
        r.add(Kind.PROBLEM, "answers", f"stopped answering during the probe: {exc}")
    _heartbeat(r, master, node)
    return r


class _Judge:
    """Every check after the first answer, section by section, in the order the table shows them."""

    def __init__(self, r: DriveReport, read: _Reader, device_type: int | None, expect: Expectation) -> None:
        self.r, self.read, self.device_type, self.expect = r, read, device_type, expect

    def add(self, kind: Kind, index: Obj, text: str) -> None:
        self.r.add(kind, _topic(index), text)

    def told(self, index: Obj) -> bool:
        """A finding about the object is already in the report."""
        return bool(self.r.about(_topic(index)))

    def get(self, index: Obj, sub: int, dtype: DataType, refused: Kind = Kind.WARNING) -> int | None:
        """None where the drive lacks the object or refuses the read; a refusal is recorded as
        `refused` (a problem for what bring-up reads, a warning for what it can do without)."""
        try:
            return self.read.get(index, sub, dtype)
        except DriveError as exc:
            self.add(refused, index, exc.reason)
            return None

    def needed(self, index: Obj, sub: int, dtype: DataType, why: str) -> int | None:
        value = self.get(index, sub, dtype, Kind.PROBLEM)
        if value is None and not any(f.topic == _topic(index) for f in self.r.problems):
            self.add(Kind.PROBLEM, index, f"the drive has no 0x{index:04X}:{sub}; {why}")
        return value

    def all(self) -> None:
        self.identity()
        self.profile()
        self.state()
        self.pdos()
        self.units()
        self.heartbeat_and_sync()
        self.position()

    def identity(self) -> None:
        """Identity."""
        ident = [self.get(Obj.IDENTITY_OBJECT, s, U32) for s in (1, 2, 3, 4)]
        if all(v is None for v in ident):
            if not self.told(Obj.IDENTITY_OBJECT):
                self.add(Kind.ABSENT, Obj.IDENTITY_OBJECT, "no identity object")
        else:
            vendor, product, revision, serial = (("-" if v is None else f"0x{v:08X}") for v in ident)
            self.add(
                Kind.INFO,
                Obj.IDENTITY_OBJECT,
                f"vendor {vendor}, product {product}, revision {revision}, serial {serial}",
            )

    def profile(self) -> None:
        """Device profile and modes."""
        if self.device_type is None:
            self.add(
                Kind.PROBLEM,
                Obj.DEVICE_TYPE,
                f"the drive has no {Obj.DEVICE_TYPE.hex}; the rig needs a CiA 402 drive",
            )
        elif self.device_type & 0xFFFF != PROFILE_402:
            self.add(Kind.PROBLEM, Obj.DEVICE_TYPE, f"0x{self.device_type:08X} is not a CiA 402 drive")
        else:
            self.add(Kind.OK, Obj.DEVICE_TYPE, f"0x{self.device_type:08X}: CiA 402 drive")
        supported = Obj.SUPPORTED_DRIVE_MODES
        modes = self.needed(supported, 0, U32, "the rig needs cyclic synchronous torque (mode 10)")
        if modes is not None:
            if modes & CST_BIT:
                self.add(Kind.OK, supported, f"0x{modes:08X}: has cyclic synchronous torque (mode 10)")
            else:
                self.add(
                    Kind.PROBLEM,
                    supported,
                    f"0x{modes:08X} lacks cyclic synchronous torque (mode 10, bit 9): "
                    "the rig drives torque only",
                )
        display = Obj.MODES_OF_OPERATION_DISPLAY
        shown = self.needed(display, 0, I8, "the rig checks the mode it sets there")
        if shown == MODE_CST:
            self.add(Kind.OK, display, f"{shown} (CST)")
        elif shown is not None:
            mode = Obj.MODES_OF_OPERATION
            self.add(Kind.WRITE, display, f"{shown}; the rig would write {mode.hex} = {MODE_CST} (CST)")

    def state(self) -> None:
        """State and errors."""
        sw = self.needed(Obj.STATUSWORD, 0, U16, "the rig reads the drive's state from it")
        if sw is not None:
            try:
                state: PowerState | None = state_from_statusword(sw)
            except ValueError:
                state = None
                self.add(Kind.PROBLEM, Obj.STATUSWORD, f"0x{sw:04X} encodes no CiA 402 state")
            if state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
                code = self.get(Obj.ERROR_CODE, 0, U16)
                what = "" if code is None else f", error code 0x{code:04X} ({emcy.describe(code)})"
                self.add(
                    Kind.PROBLEM,
                    Obj.STATUSWORD,
                    f"in fault (0x{sw:04X}{what}): clear the cause; bring-up then needs --reset-faults",
                )
            elif state == PowerState.OPERATION_ENABLED:
                self.add(
                    Kind.WARNING,
                    Obj.STATUSWORD,
                    f"operation enabled (0x{sw:04X}): another master is driving it",
                )
            elif state is not None:
                self.add(Kind.OK, Obj.STATUSWORD, f"0x{sw:04X}: {state.value}")
        register = self.get(Obj.ERROR_REGISTER, 0, U8)
        if register:
            self.add(Kind.WARNING, Obj.ERROR_REGISTER, f"0x{register:02X}: {_register_text(register)}")
        elif register is not None:
            self.add(Kind.OK, Obj.ERROR_REGISTER, "0x00: no error")
        _history(self.r, self.get)

    def pdos(self) -> None:
        """PDOs."""
        for spec in pdo.RIG_PDOS:
            _pdo(self.r, self.read, spec)

    def units(self) -> None:
        """Units, and the joint mapping they make with the configuration (long: each object read,
        then the mapping they make, then what the table says of it; split, the reads would part
        from their checks)."""
        encoder, gear = Obj.POSITION_ENCODER_RESOLUTION, Obj.GEAR_RATIO
        increments = self.needed(encoder, 1, U32, "the rig reads the encoder resolution")
        revolutions = self.needed(encoder, 2, U32, "the rig reads the encoder resolution")
        # bring-up reads 0x6091 where the drive has it: a refused read stops it
        motor = self.get(gear, 1, U32, Kind.PROBLEM)
        shaft = self.get(gear, 2, U32, Kind.PROBLEM)
        rated = self.needed(Obj.MOTOR_RATED_TORQUE, 0, U32, "the rig reads the motor's rated torque")
        max_pm = self.needed(Obj.MAX_TORQUE, 0, U16, "the rig reads the torque limit")
        polarity = self.get(Obj.POLARITY, 0, U8)
        if increments is not None and revolutions is not None:
            self.add(Kind.INFO, encoder, f"{increments} increments per {revolutions} motor revolution(s)")
        drive_gear = None if motor is None or shaft is None else (motor, shaft)
        if drive_gear is None and not self.told(gear):
            self.add(Kind.ABSENT, gear, "no gear ratio object; the configured one applies")
        if polarity is None:
            if not self.told(Obj.POLARITY):
                self.add(Kind.ABSENT, Obj.POLARITY, "no polarity object")
        elif polarity & (POLARITY_POSITION | POLARITY_VELOCITY):
            self.add(
                Kind.INFO,
                Obj.POLARITY,
                f"0x{polarity:02X}: the drive inverts what it reports; drives.direction applies on top",
            )
        else:
            self.add(Kind.INFO, Obj.POLARITY, f"0x{polarity:02X}: not inverted")
        if None not in (increments, revolutions, rated, max_pm):
            assert (
                increments is not None
                and revolutions is not None
                and rated is not None
                and max_pm is not None
            )
            try:
                self.r.mapping = resolve(
                    self.expect.joint,
                    increments,
                    revolutions,
                    rated,
                    max_pm,
                    drive_gear,
                    self.expect.gear_field,
                )
            except MappingError as exc:
                topic = _topic(gear) if "gear ratio" in str(exc) else "units"
                self.r.add(Kind.PROBLEM, topic, str(exc))
        if self.r.mapping is not None:
            m = self.r.mapping
            if drive_gear is not None:
                self.add(
                    Kind.OK,
                    gear,
                    f"{drive_gear[0]}:{drive_gear[1]} = {m.gear_ratio:g}, as configured"
                    if self.expect.joint.gear_ratio is not None
                    else f"{drive_gear[0]}:{drive_gear[1]} = {m.gear_ratio:g}, taken from the drive",
                )
            self.add(
                Kind.INFO,
                Obj.MOTOR_RATED_TORQUE,
                f"motor {m.rated_torque:g} N m; joint {m.joint_rated_torque:g} N m per 1000 per mille "
                f"(gear {m.gear_ratio:g} x efficiency {m.efficiency:g})",
            )
            self.add(
                Kind.INFO,
                Obj.MAX_TORQUE,
                f"{m.max_permille} per mille: joint torque up to {abs(m.torque(m.max_permille)):g} N m",
            )

    def heartbeat_and_sync(self) -> None:
        """Heartbeat and SYNC settings."""
        producer = self.get(Obj.PRODUCER_HEARTBEAT_TIME, 0, U16)
        if producer is None:
            if not self.told(Obj.PRODUCER_HEARTBEAT_TIME):
                self.add(Kind.ABSENT, Obj.PRODUCER_HEARTBEAT_TIME, "no producer heartbeat object")
        elif producer == 0:
            self.add(
                Kind.WARNING,
                Obj.PRODUCER_HEARTBEAT_TIME,
                "0: the drive sends no heartbeat (a reboot goes unseen)",
            )
        else:
            self.add(Kind.INFO, Obj.PRODUCER_HEARTBEAT_TIME, f"the drive sends one every {producer} ms")
        if self.expect.consumer_heartbeat_ms:
            wanted = (self.expect.master_node << 16) | self.expect.consumer_heartbeat_ms
            watchdog = Obj.CONSUMER_HEARTBEAT_TIME
            consumer = self.needed(watchdog, 1, U32, "the rig writes its heartbeat watchdog there")
            if consumer == wanted:
                self.add(
                    Kind.OK,
                    watchdog,
                    f"0x{consumer:08X}: watches node {self.expect.master_node}, "
                    f"{self.expect.consumer_heartbeat_ms} ms",
                )
            elif consumer is not None:
                self.add(
                    Kind.WRITE,
                    watchdog,
                    f"0x{consumer:08X}; the rig would write 0x{wanted:08X} (fault after "
                    f"{self.expect.consumer_heartbeat_ms} ms without node "
                    f"{self.expect.master_node}'s heartbeat)",
                )
        period_us = round(self.expect.period * 1e6)
        cycle_period = Obj.COMMUNICATION_CYCLE_PERIOD
        cycle = self.needed(cycle_period, 0, U32, "the rig writes its SYNC period there")
        if cycle == period_us:
            self.add(Kind.OK, cycle_period, f"{cycle} us")
        elif cycle is not None:
            self.add(Kind.WRITE, cycle_period, f"{cycle} us; the rig would write {period_us} us")

    def position(self) -> None:
        """Where the joint is."""
        actual = Obj.POSITION_ACTUAL_VALUE
        position = self.needed(actual, 0, I32, "the rig reads the joint's position")
        if position is not None and self.r.mapping is not None:
            self.r.joint_angle = q = self.r.mapping.position(position)
            self.add(
                Kind.INFO,
                actual,
                f"{position} increments: joint angle {q:.6f} rad ({math.degrees(q):.3f} deg)",
            )
        elif position is not None:
            self.add(Kind.INFO, actual, f"{position} increments (no joint angle: the mapping is unusable)")


def _history(r: DriveReport, get: _Get) -> None:
    field, topic = Obj.PRE_DEFINED_ERROR_FIELD, _topic(Obj.PRE_DEFINED_ERROR_FIELD)
    count = get(field, 0, U8)
    if count is None:
        if not r.about(topic):  # refused, not absent: already told
            r.add(Kind.ABSENT, topic, "no pre-defined error field")
        return
    if count == 0:
        r.add(Kind.OK, topic, "empty")
        return
    codes = [get(field, i, U32) for i in range(1, count + 1)]
    listed = ", ".join(
        "?" if c is None else f"0x{c & 0xFFFF:04X} ({emcy.describe(c & 0xFFFF)})" for c in codes
    )
    r.add(Kind.WARNING, topic, f"{count}, newest first: {listed}")


def _pdo(r: DriveReport, read: _Reader, spec: pdo.PdoSpec) -> None:
    topic = f"{spec.name} (0x{spec.communication:04X}/0x{spec.mapping:04X})"
    try:
        _pdo_checks(r, read, spec, topic)
    except NoAnswerError as exc:
        raise _GoneError(exc.reason) from None
    except DriveError as exc:  # an answer that makes no sense
        r.add(Kind.PROBLEM, topic, exc.reason)


def _pdo_checks(r: DriveReport, read: _Reader, spec: pdo.PdoSpec, topic: str) -> None:
    wanted = (spec.cob_id(r.node), pdo.SYNCHRONOUS, spec.mapping_values())
    try:
        found = read_pdo(read.master, r.node, spec, read.timeout)
    except SdoAbortError as exc:
        why = "the drive lacks it" if exc.code in _ABSENT else "reading it failed"
        r.add(Kind.PROBLEM, topic, f"{why} ({exc.reason}); the rig needs {pdo_text(spec, wanted)}")
        return
    if pdo_is_wanted(found, wanted):
        r.add(Kind.OK, topic, pdo_text(spec, found))
        return
    # What reads can tell of whether the rig could write its own: room for its entries, and the
    # objects it maps. A drive that refuses the write anyway fails the bring-up, naming the entry.
    n = len(found[2])
    for sub in range(n + 1, len(wanted[2]) + 1):
        try:
            if read.get(spec.mapping, sub, U32) is not None:
                continue
        except SdoAbortError:
            continue  # it exists, whatever it thinks of the read
        r.add(
            Kind.PROBLEM,
            topic,
            f"{pdo_text(spec, found)}: room for {sub - 1} mapped objects (0x{spec.mapping:04X}:{sub} does "
            f"not exist), the rig maps {len(wanted[2])}: a fixed mapping; remap it with its vendor's tool",
        )
        return
    for index, sub, bits in spec.objects:
        try:
            present = read.get(index, sub, U16 if bits == 16 else U32) is not None
        except SdoAbortError:
            present = True  # it exists, whatever it thinks of the read
        if not present:
            r.add(Kind.PROBLEM, topic, f"the drive has no 0x{index:04X}:{sub} to map into {spec.name}")
            return
    r.add(Kind.WRITE, topic, f"{pdo_text(spec, found)}; the rig would write {pdo_text(spec, wanted)}")


def _heartbeat(r: DriveReport, master: Master, node: int) -> None:
    """The NMT state the drive's heartbeat told while the probe ran (heard, not asked)."""
    states = [f.data[0] for f in master.backlog if f.can_id == HEARTBEAT + node and len(f.data) == 1]
    if not states:
        return
    try:
        state = nmt.NmtState(states[-1] & 0x7F)
    except ValueError:
        return
    name = state.name.lower().replace("_", "-")
    if state == nmt.NmtState.OPERATIONAL:
        r.add(Kind.WARNING, "NMT state", f"{name} (heartbeat): another master has started it")
    else:
        r.add(Kind.INFO, "NMT state", f"{name} (heartbeat)")


def _register_text(register: int) -> str:
    bits = [e.name.lower() for e in emcy.ErrorRegister if register & e]
    return ", ".join(bits) or "manufacturer bits"


def format_report(report: ProbeReport) -> str:
    """One table per drive, then the verdict."""
    out: list[str] = []
    for d in report.drives:
        out.append(f"node {d.node}")
        width = max((len(f.topic) for f in d.findings), default=0)
        for f in d.findings:
            out.append(f"  {f.kind.value:<8} {f.topic:<{width}}  {f.text}")
        writes = len(d.of(Kind.WRITE))
        if d.ok:
            verdict = "the rig could run with it" + (
                f"; bring-up writes {writes} setting(s)" if writes else ""
            )
        else:
            verdict = f"the rig cannot run with it: {len(d.problems)} problem(s)"
        out.append(f"  => {verdict}")
        out.append("")
    if report.ok:
        out.append("rig probe: the rig could run with these drives (nothing was written)")
    else:
        out.append("rig probe: the rig cannot run:")
        out += [f"  {line}" for line in report.reasons()]
    return "\n".join(out)
