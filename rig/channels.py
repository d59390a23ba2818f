"""Every channel the rig publishes on Zenoh, declared once: its key under rig/<id>/, its
message Struct (the schema's source), its MCAP topic and schema title. The key expressions
(rig.zenoh_session.Keys), the run file's channels (rig.supervisor.mcap_log) and the
generated JSON schemas (rig.jsonschema, schemas/json/) all read this table."""

from __future__ import annotations

from dataclasses import dataclass

import msgspec

from rig import messages as m


@dataclass(frozen=True)
class Channel:
    suffix: str  # the key after rig/<id>/, e.g. "controller/sample"
    struct: type[msgspec.Struct]
    #: each message supersedes the one before (a process's periodic status): one lost in transit
    #: (Zenoh drops what is in flight when a link closes, even under CongestionControl.BLOCK) is
    #: counted and named, not the end of the run. Every other channel's messages must all arrive.
    superseding: bool = False
    #: a stream of a message a cycle (or a few): the telemetry pipe takes its messages a few
    #: kilobytes at a time (rig.runtime.telemetry), the other channels' at once
    per_cycle: bool = False

    @property
    def title(self) -> str:
        """The schema's name, in the MCAP file and schemas/json/."""
        return f"rig.{self.struct.__name__}"

    @property
    def topic(self) -> str:
        """The MCAP topic (and Foxglove's name for it)."""
        return "/" + self.suffix


EMULATOR_TRUTH = Channel("emulator/truth", m.EmulatorTruth, per_cycle=True)
EMULATOR_STATUS = Channel("emulator/status", m.EmulatorStatus, superseding=True)
CONTROLLER_SAMPLE = Channel("controller/sample", m.ControllerSample, per_cycle=True)
CONTROLLER_ITERATION = Channel("controller/iteration", m.IterationSummary)
CONTROLLER_EVENT = Channel("controller/event", m.ControllerEvent)
CONTROLLER_STATUS = Channel("controller/status", m.ControllerStatus, superseding=True)

CHANNELS = (
    EMULATOR_TRUTH,
    EMULATOR_STATUS,
    CONTROLLER_SAMPLE,
    CONTROLLER_ITERATION,
    CONTROLLER_EVENT,
    CONTROLLER_STATUS,
)
BY_SUFFIX = {c.suffix: c for c in CHANNELS}
BY_TITLE = {c.title: c for c in CHANNELS}
