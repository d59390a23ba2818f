"""The controller's guard over its bus and its drives, as plain code: bus supervision
(rig.drive.buswatch) and the re-reading of the drives' settings (rig.controller.settings),
with what they found waiting for the next cycle to stop the drives."""

from __future__ import annotations

from collections import Counter

from rig.controller.settings import SettingsCheck
from rig.drive.buswatch import BusRules, BusWatch
from rig.drive.frame import Frame
from rig.drive.sync import periods_in

#: realtime, between trials: a settings read unanswered for this long is asked again, s
SETTINGS_ANSWER_WITHIN = 0.1
#: realtime, between trials: at most one settings read per this many cycles (a real bus at 1 kHz
#: is already most of the way full with SYNC and PDOs; a round of 10 reads then takes ~50 ms).
#: In cycles, not time: the budget (rig.drive.budget) leaves each cycle the same share free at
#: any rate, and one read in a cycle's share is what the rig knows to fit.
SETTINGS_EVERY_CYCLES = 5


class BusGuard:
    def __init__(self, nodes: tuple[int, ...], rules: BusRules, period: float = 0.001, bus: str = "") -> None:
        """period: the control period, s; bus: the bus's name, said in every finding (empty: a
        rig of one bus, which names none)."""
        self.bus = bus
        self.watch = BusWatch(nodes, rules, period)
        self.answer_cycles = periods_in(SETTINGS_ANSWER_WITHIN, period)
        self.settings = SettingsCheck(nodes)
        #: violations by COB-ID, warnings included (each COB-ID's first is an event)
        self.violations: Counter[int] = Counter()
        self._found: list[str] = []
        self._mark = 0  # rounds of the settings check when the last trial ended
        self._asked = 0  # cycle of the outstanding settings read

    def frame(self, f: Frame) -> str | None:
        """One received frame; the event to log if it is a COB-ID's first violation."""
        v = self.watch.frame(f)
        if v is None:
            return None
        self.violations[v.cob_id] += 1
        text = f"bus {self.bus}: {v.text}" if self.bus else v.text
        self._found.append(text)
        return (text if self.bus else f"bus: {text}") if self.violations[v.cob_id] == 1 else None

    def settings_answer(self, node: int, data: bytes) -> str | None:
        """A drive's SDO answer to a settings read; the event to log if a setting changed."""
        changed = self.settings.answer(node, data)
        if changed is None:
            return None
        if self.bus:
            changed = f"bus {self.bus}: {changed}"
        self._found.append(changed)
        return f"settings: {changed}"

    def settings_request(self, cycle: int) -> Frame | None:
        """The next settings read to send with this cycle's RPDOs, if one is due."""
        if cycle - self._asked > self.answer_cycles:
            self.settings.lost()
        if cycle - self._asked < SETTINGS_EVERY_CYCLES:
            return None
        req = self.settings.next_request()
        if req is not None:
            self._asked = cycle
        return req

    def trial_ended(self) -> None:
        """The settings are read again from the start before the next trial."""
        self._mark = self.settings.restart()

    @property
    def read_again(self) -> bool:
        """Whether every setting was read again since the last trial ended."""
        return self.settings.rounds > self._mark

    def take(self) -> list[str]:
        """What was found since the last call: reasons to stop the drives, oldest first."""
        found, self._found = self._found, []
        return found

    def add(self, reason: str) -> None:
        self._found.append(reason)
