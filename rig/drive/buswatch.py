"""Bus supervision for a CANopen master, as pure code: which frames on the bus say that
someone else is driving it.

CANopen has no authentication. What a real master does instead is watch the bus: the
rig's controller is the only SYNC producer and NMT master, the only sender of its drives'
RPDOs and SDO requests, and its drives are the only producers of their TPDOs. A frame
that breaks one of these rules is a `Violation`, named by its COB-ID and what was wrong.
The controller never receives its own frames (SocketCAN and the rig's loopback do not
echo them), so any SYNC, NMT command or RPDO it sees is somebody else's.

`ForeignMaster` is the same rules before bring-up: what a master listening on a bus
hears that says another master is already active on it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import NamedTuple

from rig.drive.frame import (
    EMCY,
    HEARTBEAT,
    NMT,
    RPDO1,
    SDO_RX,
    SDO_TX,
    SYNC,
    TPDO1,
    TPDO2,
    Frame,
    function_code,
)
from rig.drive.nmt import NmtState
from rig.drive.sync import periods_in

#: RPDO1..4 function codes (CiA 301 predefined connection set)
RPDOS = (RPDO1, 0x300, 0x400, 0x500)
#: how long a process listens to the bus before it takes part, s: longer than the rig's own
#: heartbeat periods, so an idle rig's master and drives are heard too
LISTEN_FIRST = 0.3
#: a TPDO is expected for a SYNC sent within this long, s: a drive that stalled catches up on
#: the SYNCs queued meanwhile (seen here: 10-40 ms machine stalls, whatever the period)
TPDO_EXPECTED_WITHIN = 1.0


class Violation(NamedTuple):
    cob_id: int
    text: str

    def __str__(self) -> str:
        return self.text


def _state_name(state: int) -> str:
    try:
        return NmtState(state).name.lower().replace("_", "-")
    except ValueError:
        return f"0x{state:02X}"


@dataclass(frozen=True)
class BusRules:
    """Who may be on the bus besides the master and its drives."""

    master_id: int = 127
    #: nodes whose heartbeat and boot-up are expected (an I/O module, say)
    expected: tuple[int, ...] = ()


class BusWatch:
    """Frames in, violations out; `sync_sent()` for each SYNC the master sends. A drive once
    seen operational (its heartbeat, or a TPDO) that boots or leaves operational is a violation."""

    def __init__(self, drives: Iterable[int], rules: BusRules | None = None, period: float = 0.001) -> None:
        """period: the control period, s (SYNC's)."""
        self.drives = tuple(drives)
        self.rules = rules or BusRules()
        #: SYNCs a TPDO may still answer (TPDO_EXPECTED_WITHIN at this period)
        self.expected_for = periods_in(TPDO_EXPECTED_WITHIN, period)
        self._tpdos = [base + n for n in self.drives for base in (TPDO1, TPDO2)]
        #: per TPDO COB-ID: the SYNCs (by count) still owed a TPDO
        self._owed: dict[int, deque[int]] = {c: deque() for c in self._tpdos}
        self._syncs = 0
        self._operational: set[int] = set()
        #: frames of COB-IDs the rig does not use (no rule is broken: they are counted, and a
        #: fault beside many of them is named by them: rig.runtime.incidents)
        self.foreign = 0

    def sync_sent(self) -> None:
        self._syncs += 1
        oldest = self._syncs - self.expected_for
        for owed in self._owed.values():
            owed.append(self._syncs)
            while owed and owed[0] <= oldest:
                owed.popleft()

    def frame(self, f: Frame) -> Violation | None:
        """One frame received by the master; a violation if it breaks the rules."""
        cid = f.can_id
        if cid in self._owed:  # one of its drives' TPDOs: most of what it receives, looked up first
            return self._tpdo(cid, cid & 0x7F)
        if cid == NMT:
            what = f"0x{f.data[0]:02X} for node {f.data[1]}" if len(f.data) == 2 else f"[{f.data.hex()}]"
            return Violation(cid, f"an NMT command it did not send (COB-ID 0x000, {what}): another master")
        if cid == SYNC:
            return Violation(cid, "a SYNC it did not send (COB-ID 0x080): another SYNC producer")
        code, node = function_code(cid)
        if node in self.drives:
            if code in RPDOS:
                return Violation(cid, f"an RPDO for node {node} from another device (COB-ID 0x{cid:03X})")
            if code == SDO_RX:
                return Violation(cid, f"an SDO request to node {node} from another client (0x{cid:03X})")
            if code in (TPDO1, TPDO2):
                return self._tpdo(cid, node)
            if code == HEARTBEAT and len(f.data) == 1:
                return self._drive_state(cid, node, f.data[0])
            return None
        if code == HEARTBEAT:
            if node == self.rules.master_id:
                text = f"a heartbeat from node {node}, the master's own id (COB-ID 0x{cid:03X})"
                return Violation(cid, text + ": another master")
            if node not in self.rules.expected:
                text = f"a heartbeat or boot-up from node {node} (COB-ID 0x{cid:03X})"
                return Violation(cid, text + ", neither a drive, the master nor a node expected on the bus")
            return None
        self.foreign += 1
        return None

    def _tpdo(self, cid: int, node: int) -> Violation | None:
        self._operational.add(node)
        if not self._syncs:
            return None  # left from before this master's first SYNC
        owed = self._owed[cid]
        if owed:
            owed.popleft()
            return None
        return Violation(
            cid,
            f"TPDO 0x{cid:03X} of node {node} once more than the SYNCs sent: "
            "another device produces its COB-ID",
        )

    def _drive_state(self, cid: int, node: int, state: int) -> Violation | None:
        if node not in self._operational:
            if state == NmtState.OPERATIONAL:
                self._operational.add(node)
            return None
        if state == NmtState.BOOTUP:
            return Violation(cid, f"node {node} booted mid-run (boot-up, COB-ID 0x{cid:03X})")
        if state != NmtState.OPERATIONAL:
            return Violation(cid, f"node {node} left operational mid-run (heartbeat: {_state_name(state)})")
        return None


class ForeignMaster:
    """What a master hears on a bus before it takes it: frames only another active master
    (or its drives answering it) would send. `heard()` names them, in order of first seen."""

    def __init__(self, drives: Iterable[int], master_id: int = 127) -> None:
        self.drives = tuple(drives)
        self.master_id = master_id
        self._heard: dict[str, None] = {}

    def frame(self, f: Frame) -> None:
        cid = f.can_id
        code, node = function_code(cid)
        if cid == SYNC:
            self._heard["SYNC"] = None
        elif cid == NMT:
            self._heard["NMT commands"] = None
        elif code == HEARTBEAT and node == self.master_id:
            self._heard[f"heartbeat 0x{cid:03X}"] = None
        elif node in self.drives and code in RPDOS:
            self._heard[f"RPDOs 0x{cid:03X}"] = None
        elif node in self.drives and code == SDO_RX:
            self._heard[f"SDO requests 0x{cid:03X}"] = None

    def heard(self) -> list[str]:
        return list(self._heard)


class DrivesPresent:
    """What an emulator hears before it boots drives with these node ids: frames that only a
    drive with one of those ids sends (so another one is on the bus)."""

    def __init__(self, nodes: Iterable[int]) -> None:
        self.nodes = tuple(nodes)
        self._heard: dict[int, None] = {}

    def frame(self, f: Frame) -> None:
        code, node = function_code(f.can_id)
        if node in self.nodes and code in (HEARTBEAT, TPDO1, TPDO2, SDO_TX, EMCY):
            self._heard[f.can_id] = None

    def heard(self) -> list[int]:
        return list(self._heard)
