"""Every message the rig puts on Zenoh, as msgspec Structs: the wire format is the log format.

Payloads are JSON (msgspec.json); the supervisor writes the bytes it receives
into MCAP unchanged, with a JSON schema generated from the same Struct.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Fraction = Annotated[float, msgspec.Meta(ge=0, le=1)]
Count = Annotated[int, msgspec.Meta(ge=0)]
Pair = tuple[float, float]


class _Message(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True, tag_field="cmd"):
    pass


# --- plant emulator ----------------------------------------------------------


class EmulatorTruth(_Message, frozen=True):
    """Ground truth at each SYNC (what real drives cannot tell), published at the SYNC rate."""

    seq: int
    t: float  # trial time since the last reset, s
    k: int  # SYNCs since the last reset
    q: Pair  # rad
    qd: Pair  # rad/s
    tau: Pair  # joint torque acting now, N m
    payload: float  # kg
    disturbance: bool
    friction: bool


class DriveStatus(_Message, frozen=True):
    node_id: int
    nmt: str
    power: str
    fault: str | None
    target_permille: int
    active_permille: int


class EmulatorStatus(_Message, frozen=True):
    clock: str
    timing: str
    t: float
    k: int
    syncs: int
    payload: float
    disturbance: bool
    friction: bool
    drives: list[DriveStatus]
    #: frames refused, by reason (emulator-level, and per drive as "nodeN.reason")
    rejected: dict[str, int]
    #: EMCY messages sent, by error code (hex)
    emcy: dict[str, int]
    frames_in: int
    frames_out: int


class SetScenario(_Message, frozen=True, tag="scenario"):
    """Change what the arm carries and suffers, from the next physics step on (unset: unchanged)."""

    payload: NonNegative | None = None
    disturbance: bool | None = None
    friction: bool | None = None


class Reset(_Message, frozen=True, tag="reset"):
    """Place the arm exactly at (q, qd), trial time 0, torques cleared."""

    q: Pair
    qd: Pair = (0.0, 0.0)


class InjectFaults(_Message, frozen=True, tag="faults"):
    """Misbehave on purpose (replaces the previous injection; all zero/false = behave)."""

    drop_fraction: Fraction = 0.0
    delay_syncs: Count = 0
    corrupt: Count = 0
    silent: bool = False
    seed: int = 0


class GetStatus(_Message, frozen=True, tag="status"):
    pass


EmulatorCommand = SetScenario | Reset | InjectFaults | GetStatus


class EmulatorReply(_Message, frozen=True):
    ok: bool
    error: str | None = None
    status: EmulatorStatus | None = None


def decode_command(payload: bytes, kind: object) -> object:
    """Decode a command; raises ValueError with msgspec's message naming the bad field."""
    try:
        return msgspec.json.decode(payload, type=kind)
    except msgspec.DecodeError as exc:  # ValidationError is a DecodeError
        raise ValueError(str(exc)) from None
