"""What the frames the master receives carry for its cycle, sorted by kind (pure: frames in).

A cycle's feedback is the TPDO1 and TPDO2 of each drive after its SYNC; TPDOs that arrive
before the SYNC (late ones of an earlier cycle) are of no use and are dropped when the cycle
begins. EMCYs and SDO answers are kept until the cycle takes them, however they arrived
(during bring-up's SDO waits, between cycles, or within one).
"""

from __future__ import annotations

from rig.controller.core import Feedback
from rig.drive import emcy, pdo
from rig.drive.frame import EMCY, SDO_TX, TPDO1, TPDO2, Frame, function_code


class Inbox:
    def __init__(self, nodes: tuple[int, ...], buses: tuple[int, ...] = ()) -> None:
        """nodes: each joint's drive's; buses: each joint's bus, from 0 (empty: all on one)."""
        on = buses or (0,) * len(nodes)
        #: per bus: the joint of each node id
        self._index: list[dict[int, int]] = [{} for _ in range(max(on, default=0) + 1)]
        for j, (b, n) in enumerate(zip(on, nodes, strict=True)):
            self._index[b][n] = j
        #: per bus: the joint of each TPDO1's and each TPDO2's COB-ID
        self._tpdo1 = [{TPDO1 + n: j for n, j in index.items()} for index in self._index]
        self._tpdo2 = [{TPDO2 + n: j for n, j in index.items()} for index in self._index]
        self._joints = len(nodes)
        self._on_bus = [tuple(j for j, b in enumerate(on) if b == k) for k in range(len(self._index))]
        self.feedback = tuple(Feedback() for _ in nodes)
        #: (joint, EMCY error code), in arrival order: the joint, since node ids repeat across buses
        self.emcys: list[tuple[int, int]] = []
        #: per bus: (node, SDO answer data), in arrival order
        self._sdo_answers: list[list[tuple[int, bytes]]] = [[] for _ in self._index]
        self._missing = 2 * len(nodes)

    @property
    def sdo_waiting(self) -> bool:
        """SDO answers not yet taken, on any bus (none, nearly every cycle)."""
        return any(self._sdo_answers)

    @property
    def sdo_answers(self) -> list[tuple[int, bytes]]:
        """The first bus's SDO answers (a rig of one bus: all of them)."""
        return self._sdo_answers[0]

    def new_cycle(self) -> None:
        """A SYNC is sent: the feedback starts empty."""
        self.feedback = tuple(Feedback() for _ in range(self._joints))
        self._missing = 2 * self._joints

    @property
    def complete(self) -> bool:
        """Every drive's TPDO1 and TPDO2 arrived since the SYNC."""
        return self._missing == 0

    @property
    def missed(self) -> int:
        """Drives with a TPDO missing."""
        return sum(f.statusword is None or f.velocity is None for f in self.feedback)

    def missed_on(self, bus: int) -> int:
        """This bus's drives with a TPDO missing."""
        fb = self.feedback
        return sum(fb[j].statusword is None or fb[j].velocity is None for j in self._on_bus[bus])

    def frame(self, f: Frame, bus: int = 0) -> bool:
        """Sort one frame received on this bus; True if it is a drive's TPDO (its feedback is
        this cycle's). Frames of other nodes or kinds are not the inbox's: bus supervision sees
        every frame."""
        cid = f.can_id
        if (j := self._tpdo1[bus].get(cid)) is not None:  # every drive's, every cycle: at once
            if len(f.data) != 8:
                return False
            fb = self.feedback[j]
            self._missing -= fb.statusword is None
            fb.statusword, fb.position, fb.torque = pdo.tpdo1_fields(f.data)
            return True
        if (j := self._tpdo2[bus].get(cid)) is not None:
            if len(f.data) != 4:
                return False
            fb = self.feedback[j]
            self._missing -= fb.velocity is None
            (fb.velocity,) = pdo.decode_tpdo2(f.data)
            return True
        code, node = function_code(cid)
        j = self._index[bus].get(node)  # SYNC and NMT are node 0, never a drive
        if j is None:
            return False
        if code == EMCY:  # of any length: logged and counted like any other (rig.drive.emcy.decode_any)
            self.emcys.append((j, emcy.decode_any(f.data).code))
        elif code == SDO_TX:
            self._sdo_answers[bus].append((node, f.data))
        return False

    def take_emcys(self) -> list[tuple[int, int]]:
        out, self.emcys = self.emcys, []
        return out

    def take_sdo_answers(self, bus: int = 0) -> list[tuple[int, bytes]]:
        """This bus's SDO answers since the last call."""
        out, self._sdo_answers[bus] = self._sdo_answers[bus], []
        return out
