"""The drive settings a trial's numbers depend on, re-read between trials, as pure code.

Bring-up reads each drive's mode, maximum and rated torque and encoder resolution and the
controller computes with them from then on. A drive whose settings change behind its back
(a configuration tool on the bus, a panel, another master) would make every later trial
wrong without a word: so between trials the controller reads them again, one SDO upload at
a time, and a value that differs from bring-up's stops the drives, naming it.
"""

from __future__ import annotations

from dataclasses import dataclass

from rig.drive import sdo
from rig.drive.frame import Frame
from rig.drive.objects import Obj
from rig.drive.od import DataType, size, unpack


@dataclass(frozen=True)
class Watched:
    name: str
    index: Obj
    sub: int
    dtype: DataType


WATCHED = (
    Watched("modes of operation", Obj.MODES_OF_OPERATION, 0, DataType.INTEGER8),
    Watched("max torque", Obj.MAX_TORQUE, 0, DataType.UNSIGNED16),
    Watched("rated torque", Obj.MOTOR_RATED_TORQUE, 0, DataType.UNSIGNED32),
    Watched("encoder increments", Obj.POSITION_ENCODER_RESOLUTION, 1, DataType.UNSIGNED32),
    Watched("motor revolutions", Obj.POSITION_ENCODER_RESOLUTION, 2, DataType.UNSIGNED32),
)


class SettingsCheck:
    """Requests out, answers in. `expect` records bring-up's values; `next_request` gives the
    next upload (None while one is outstanding); `answer` takes a drive's SDO answer and says
    what changed, if anything; `rounds` counts complete passes over every drive's settings."""

    def __init__(self, nodes: tuple[int, ...]) -> None:
        self.items = [(n, w) for n in nodes for w in WATCHED]
        self.expected: dict[tuple[int, int, int], int] = {}
        self.rounds = 0
        self._next = 0
        self._outstanding: tuple[int, Watched] | None = None

    def expect(self, node: int, w: Watched, value: int) -> None:
        self.expected[node, w.index, w.sub] = value

    def next_request(self) -> Frame | None:
        if self._outstanding is not None:
            return None
        node, w = self._outstanding = self.items[self._next]
        return sdo.upload_request(node, w.index, w.sub)

    def restart(self) -> int:
        """Begin a fresh pass (after a trial); returns the rounds so far, to wait beyond."""
        self._next = 0
        self._outstanding = None
        return self.rounds

    def lost(self) -> None:
        """The outstanding request went unanswered (its answer may still come: it is ignored)."""
        self._outstanding = None

    def answer(self, node: int, data: bytes) -> str | None:
        if self._outstanding is None or self._outstanding[0] != node:
            return None
        w = self._outstanding[1]
        try:
            r = sdo.decode_response(data)
        except ValueError:
            return None
        if (r.index, r.sub) != (w.index, w.sub):
            return None  # a late answer to an earlier request
        self._outstanding = None
        self._next = (self._next + 1) % len(self.items)
        if self._next == 0:
            self.rounds += 1
        if r.kind == "abort":
            return f"{_where(node, w)} can no longer be read (SDO abort {sdo.describe_abort(r.abort_code)})"
        if len(r.data) < size(w.dtype):
            return f"{_where(node, w)} answered {len(r.data)} bytes"
        return self.compare(node, w, unpack(w.dtype, r.data[: size(w.dtype)]))

    def compare(self, node: int, w: Watched, value: int) -> str | None:
        """What changed, if the value read differs from bring-up's."""
        was = self.expected.get((node, w.index, w.sub))
        if was is not None and value != was:
            return f"{_where(node, w)} reads {value}, was {was} at bring-up: changed behind the rig's back"
        return None


def _where(node: int, w: Watched) -> str:
    return f"node {node}: 0x{w.index:04X}:{w.sub} ({w.name})"
