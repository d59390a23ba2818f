"""Each CAN bus's bit budget: how long one cycle's frames take on a real wire, and whether
they fit. Plain code, no I/O (DESIGN.md rule 13).

Neither the rig's loopback bus nor vcan has a bit rate, so a set-up that runs here can fail
on the first real bus. This module counts the bits a real bus would carry per cycle, with
worst-case bit stuffing, and words the refusal for a bus over a stated limit.

Sources for the frame layouts and counts below:

- ISO 11898-1:2015, §10.4.2 (data frame fields), §10.4.2.6 (CRC field: for FD frames it holds
  the stuff count and the CRC sequence), §10.5 (bit stuffing; fixed stuff bits in the FD
  CRC field), as summarised with those section numbers in Linux's include/linux/can/length.h
  (can_frame_bits(), fixed in 2023 by "can: length: fix bitstuffing count").
- The worst-case stuffing bound floor((L - 1) / 4) for L stuffed bits: K. Tindell, A. Burns,
  A. Wellings, "Calculating Controller Area Network (CAN) message response times", Control
  Engineering Practice 3(8), 1995; restated with g = 34 (11-bit) / 54 (29-bit identifier) in
  R. Davis, A. Burns, R. Bril, J. Lukkien, "Controller Area Network (CAN) schedulability
  analysis: Refuted, revisited and revised", Real-Time Systems 35(3), 2007:
  C = (g + 8s + 13 + floor((g + 8s - 1) / 4)) bit times.
- The phases of an FD frame with bit-rate switching: CiA's CANdictionary, "arbitration
  phase": from SOF to the sample point of BRS, and again from the sample point of the CRC
  delimiter to the end of the frame and the inter-frame space; the data phase between.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from rig.drive import nmt, sync
from rig.drive.frame import FrameFormat, check_node_id
from rig.drive.pdo import RIG_PDOS

# --- frame layouts (ISO 11898-1:2015 §10.4.2) --------------------------------------------
#
# Classical base frame (CBFF), n data bytes:
#
#   field                 bits   dynamically stuffed
#   SOF                      1   yes
#   identifier              11   yes
#   RTR                      1   yes
#   IDE                      1   yes
#   r0                       1   yes
#   DLC                      4   yes
#   data                    8n   yes
#   CRC sequence            15   yes
#   CRC delimiter            1   no
#   ACK slot, ACK delimiter  2   no
#   EOF                      7   no
#   intermission             3   no
#   total              47 + 8n   stuffed region 34 + 8n (SOF .. CRC sequence)
#
# The intermission is not part of the frame, but the next frame's SOF cannot come before it,
# so back-to-back frames are 47 + 8n bits apart. The extended format (CEFF) puts SRR, IDE, the
# 18-bit identifier extension, RTR, r1 and r0 where the base format has RTR, IDE and r0:
# 20 bits more, all stuffed: 67 + 8n, stuffed region 54 + 8n.
CLASSICAL_STUFFED = {False: 34, True: 54}  # SOF .. CRC sequence, less the data; by extended
CLASSICAL_UNSTUFFED_TAIL = 13  # CRC delimiter, ACK slot and delimiter, EOF, intermission
#
# CAN FD base frame (FBFF), n data bytes (n one of FD_DATA_SIZES):
#
#   field                 bits   stuffed        phase with BRS
#   SOF                      1   dynamic        nominal
#   identifier              11   dynamic        nominal
#   RRS                      1   dynamic        nominal
#   IDE                      1   dynamic        nominal
#   FDF                      1   dynamic        nominal
#   res                      1   dynamic        nominal
#   BRS                      1   dynamic        nominal (switches at its sample point)
#   ESI                      1   dynamic        data
#   DLC                      4   dynamic        data
#   data                    8n   dynamic        data
#   stuff count              4   fixed          data   (3-bit Gray-coded count mod 8, parity)
#   CRC sequence        17 | 21  fixed          data   (CRC-17 for n <= 16, CRC-21 above)
#   fixed stuff bits     6 | 7   -              data   (one before the stuff count, one after
#                                                       every 4th bit of count + CRC)
#   CRC delimiter            1   no             data   (switches back at its sample point)
#   ACK slot, ACK delimiter  2   no             nominal
#   EOF                      7   no             nominal
#   intermission             3   no             nominal
#   total       62 + 8n (CRC-17) | 67 + 8n (CRC-21), of which 29 nominal with BRS
#
# BRS and the CRC delimiter each run partly at each rate: BRS at the nominal rate until its
# sample point, then at the data rate; the CRC delimiter the other way round. Whatever the
# two sample points, the two bits together last one nominal plus one data bit time, so
# counting BRS as nominal and the CRC delimiter as data gives the exact frame time.
# The extended format (FEFF) adds SRR, IDE and the identifier extension before RRS: 19
# bits more, all in the nominal phase. (Its stuffed region can end with a run of 5 in the
# worst pattern; the bound then counts a stuff bit there, which may be one too many.)
FD_DATA_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
FD_ARBITRATION = {False: 17, True: 36}  # SOF .. BRS; by extended
FD_CONTROL_AFTER_BRS = 5  # ESI, DLC
FD_STUFF_COUNT = 4
FD_CRC_DELIMITER = 1
FD_NOMINAL_TAIL = 12  # ACK slot and delimiter, EOF, intermission


def fd_crc_bits(data_bytes: int) -> int:
    """CRC sequence: CRC-17 up to 16 data bytes, CRC-21 above."""
    return 17 if data_bytes <= 16 else 21


def fd_fixed_stuff_bits(data_bytes: int) -> int:
    """One before the stuff count, then one after every 4th bit of stuff count + CRC: 6 | 7."""
    return 1 + (FD_STUFF_COUNT + fd_crc_bits(data_bytes)) // 4


def worst_stuff_bits(stuffed: int) -> int:
    """The most stuff bits `stuffed` bits can need. A stuff bit follows 5 equal bits and is
    itself the first bit of the next run, so at worst one comes after bit 5 and then one after
    every 4 bits more: 11111 0000 1111 0000 goes out as 11111(0) 0000(1) 1111(0) 0000(1).
    An upper bound: with the CRC in the stuffed region real frames stay below it."""
    return (stuffed - 1) // 4 if stuffed > 0 else 0


@dataclass(frozen=True)
class Bits:
    """Bits on the wire, by the rate they run at: the nominal (arbitration) rate, and CAN FD's
    data rate (only with bit-rate switching; 0 otherwise)."""

    nominal: int
    data: int = 0

    @property
    def total(self) -> int:
        return self.nominal + self.data

    def __add__(self, other: Bits) -> Bits:
        return Bits(self.nominal + other.nominal, self.data + other.data)

    def __mul__(self, k: int) -> Bits:
        return Bits(self.nominal * k, self.data * k)

    def seconds(self, nominal_rate: float, data_rate: float | None = None) -> float:
        """Time on the wire at these rates, bit/s."""
        if self.data and data_rate is None:
            raise ValueError("bits in a data phase need a data bit rate")
        return self.nominal / nominal_rate + (self.data / data_rate if data_rate else 0.0)


NO_BITS = Bits(0)


@dataclass(frozen=True)
class FrameLength:
    """A frame's length: without dynamic stuff bits (CAN FD's fixed stuff bits are always
    there, so they are counted) and with the most dynamic stuff bits its length allows."""

    unstuffed: Bits
    worst: Bits

    def __add__(self, other: FrameLength) -> FrameLength:
        return FrameLength(self.unstuffed + other.unstuffed, self.worst + other.worst)

    def __mul__(self, k: int) -> FrameLength:
        return FrameLength(self.unstuffed * k, self.worst * k)


NO_FRAMES = FrameLength(NO_BITS, NO_BITS)


def classical_frame(data_bytes: int, extended: bool = False) -> FrameLength:
    """A classical CAN data frame with data_bytes (0..8) bytes, intermission included."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classical CAN frame carries 0..8 data bytes, got {data_bytes}")
    stuffed = CLASSICAL_STUFFED[extended] + 8 * data_bytes
    unstuffed = stuffed + CLASSICAL_UNSTUFFED_TAIL
    return FrameLength(Bits(unstuffed), Bits(unstuffed + worst_stuff_bits(stuffed)))


def fd_data_size(data_bytes: int) -> int:
    """The smallest CAN FD data field that holds data_bytes (the sender pads the rest)."""
    for size in FD_DATA_SIZES:
        if size >= data_bytes >= 0:
            return size
    raise ValueError(f"a CAN FD frame carries 0..64 data bytes, got {data_bytes}")


def fd_frame(data_bytes: int, brs: bool = True, extended: bool = False) -> FrameLength:
    """A CAN FD data frame with data_bytes bytes (one of FD_DATA_SIZES), intermission included;
    with bit-rate switching (brs) the data phase is counted apart."""
    if data_bytes not in FD_DATA_SIZES:
        raise ValueError(
            f"a CAN FD data field has one of {', '.join(map(str, FD_DATA_SIZES))} bytes, got {data_bytes}"
        )
    arbitration = FD_ARBITRATION[extended]
    dynamic = arbitration + FD_CONTROL_AFTER_BRS + 8 * data_bytes  # SOF .. end of data
    data_phase = (
        FD_CONTROL_AFTER_BRS
        + 8 * data_bytes
        + FD_STUFF_COUNT
        + fd_crc_bits(data_bytes)
        + fd_fixed_stuff_bits(data_bytes)
        + FD_CRC_DELIMITER
    )
    nominal = arbitration + FD_NOMINAL_TAIL
    stuff = worst_stuff_bits(dynamic)
    # Stuff bits before BRS run at the nominal rate. In the worst pattern they follow bits 5, 9,
    # 13, ...: those after bits 1 .. arbitration - 1, floor((arbitration - 2) / 4) of them; one
    # after BRS itself is sent at the data rate. Any other pattern has no more of either, and
    # a nominal bit is the longer, so this is the longest frame too.
    stuff_nominal = worst_stuff_bits(arbitration - 1)
    unstuffed, worst = (
        Bits(nominal, data_phase),
        Bits(nominal + stuff_nominal, data_phase + stuff - stuff_nominal),
    )
    if not brs:
        unstuffed, worst = Bits(unstuffed.total), Bits(worst.total)
    return FrameLength(unstuffed, worst)


def _rate(bit_rate: int) -> str:
    if bit_rate % 1_000_000 == 0:
        return f"{bit_rate // 1_000_000} Mbit/s"
    if bit_rate % 1000 == 0:
        return f"{bit_rate // 1000} kbit/s"
    return f"{bit_rate} bit/s"


@dataclass(frozen=True)
class BusKind:
    """A bus's bit rates: classical CAN, or CAN FD with its data-phase rate (bit-rate switching
    when that is above the nominal rate). The rig's COB-IDs are 11-bit: base format. On an FD
    bus every frame is counted as an FD frame (a classical SYNC or heartbeat there would be
    longer: 55 bits at the nominal rate against 29 + 41)."""

    bit_rate: int
    fd_data_rate: int | None = None

    def __post_init__(self) -> None:
        if self.bit_rate <= 0:
            raise ValueError(f"a bit rate must be positive, got {self.bit_rate}")
        if self.fd_data_rate is not None and self.fd_data_rate < self.bit_rate:
            raise ValueError(
                f"the CAN FD data rate ({self.fd_data_rate}) is below the nominal rate ({self.bit_rate})"
            )

    @property
    def fd(self) -> bool:
        return self.fd_data_rate is not None

    @property
    def brs(self) -> bool:
        return self.fd_data_rate is not None and self.fd_data_rate > self.bit_rate

    @property
    def frame_format(self) -> FrameFormat:
        """How the rig's frames go on this bus: what is sent is what is counted here."""
        return FrameFormat(self.fd, self.brs)

    def frame(self, data_bytes: int) -> FrameLength:
        """A frame carrying data_bytes on this bus (on FD, in the smallest data field that holds them)."""
        if self.fd:
            return fd_frame(fd_data_size(data_bytes), brs=self.brs)
        return classical_frame(data_bytes)

    def seconds(self, bits: Bits) -> float:
        return bits.seconds(self.bit_rate, self.fd_data_rate)

    def __str__(self) -> str:
        if self.fd_data_rate is None:
            return f"classical CAN at {_rate(self.bit_rate)}"
        if not self.brs:
            return f"CAN FD at {_rate(self.bit_rate)} (no bit-rate switch)"
        n, d = _rate(self.bit_rate).split(), _rate(self.fd_data_rate).split()
        if n[1] == d[1]:
            return f"CAN FD at {n[0]}/{d[0]} {n[1]}"
        return f"CAN FD at {' '.join(n)} / {' '.join(d)}"


# --- what the rig sends per cycle --------------------------------------------------------

#: the rig's SYNC carries the CiA 301 counter (Master.send_sync): 1 byte
SYNC_BYTES = len(sync.encode(1).data)
#: each drive's PDOs per cycle (all synchronous, every SYNC), from the mapping the rig writes
PDO_BYTES: tuple[int, ...] = tuple(math.ceil(sum(bits for _, _, bits in p.objects) / 8) for p in RIG_PDOS)
PDO_NAMES: tuple[str, ...] = tuple(p.name for p in RIG_PDOS)
#: how many of those the master sends (the RPDOs, first); the drives send the rest after SYNC
RPDO_COUNT = sum(name.startswith("RPDO") for name in PDO_NAMES)
assert all(name.startswith("RPDO") for name in PDO_NAMES[:RPDO_COUNT]), "the RPDOs come first"
#: realtime: how much of a period the controller waits for the cycle's TPDOs (the rest is the
#: law and the RPDOs); the SYNC and every drive's TPDOs must cross the wire within it
TPDO_WAIT_OF_PERIOD = 0.8
#: a heartbeat carries the NMT state: 1 byte
HEARTBEAT_BYTES = len(nmt.encode_heartbeat(1, nmt.NmtState.OPERATIONAL).data)


@dataclass(frozen=True)
class BusSetup:
    """What a bus's load depends on: its drives, bit rates and cycle period, the PDO sizes per
    drive and cycle, and the heartbeat periods (None or 0: not counted)."""

    bus: str
    joints: tuple[tuple[str, int], ...]  # (joint name, node id), in the arm's order
    kind: BusKind
    period: float  # s
    heartbeat_period: float | None = None  # the drives' (0x1017), s
    master_heartbeat_period: float | None = None  # s
    pdo_bytes: tuple[int, ...] = PDO_BYTES
    rpdo_count: int = RPDO_COUNT  # the first this many of pdo_bytes are the master's RPDOs

    def __post_init__(self) -> None:
        if not self.period > 0:
            raise ValueError(f"the cycle period must be positive, got {self.period}")
        if not 0 <= self.rpdo_count <= len(self.pdo_bytes):
            raise ValueError(f"{self.rpdo_count} RPDOs among {len(self.pdo_bytes)} PDOs")
        nodes = [check_node_id(node) for _, node in self.joints]
        if doubles := sorted({n for n in nodes if nodes.count(n) > 1}):
            raise ValueError(f"bus {self.bus}: two drives with node id {', '.join(map(str, doubles))}")

    def with_drives(self, count: int) -> BusSetup:
        """The same bus with count drives: only their number matters to the load."""
        return replace(self, joints=tuple((f"drive {n}", n) for n in range(1, count + 1)))


@dataclass(frozen=True)
class BusLoad:
    """One bus's traffic in one cycle: SYNC and every drive's PDOs (cyclic), plus the
    heartbeats' share at their period.

    Heartbeats are occasional: every drive and the master send one per heartbeat period, so
    a cycle carries `heartbeats` of them on average (period / heartbeat period each). They
    are counted at that average share; a cycle where one lands is longer by one heartbeat
    (65 bits at most on classical CAN), which the limit's headroom is for. EMCY (a drive in
    fault: the run stops), SDO and NMT (bring-up and shut-down, not while cycling) are not
    counted.
    """

    setup: BusSetup
    cyclic: FrameLength  # the cycle's SYNC and PDOs, by phase
    frames: int  # how many frames those are
    heartbeats: float  # heartbeat frames per cycle, on average
    heartbeat: FrameLength  # one heartbeat frame
    #: the SYNC and every drive's TPDOs: what must cross the wire before the law can run
    tpdo_phase: FrameLength

    @property
    def tpdo_phase_worst_seconds(self) -> float:
        """The TPDO phase's time on the wire with worst-case stuffing (a heartbeat may land in it)."""
        kind, heartbeat = self.setup.kind, self.heartbeat.worst if self.heartbeats else NO_BITS
        return kind.seconds(self.tpdo_phase.worst) + kind.seconds(heartbeat)

    @property
    def tpdo_wait_seconds(self) -> float:
        """How long the realtime controller waits for the TPDOs after its SYNC."""
        return TPDO_WAIT_OF_PERIOD * self.setup.period

    def fits(self, limit: float) -> bool:
        """Within the load limit, and the TPDO phase within the controller's wait, worst case."""
        return self.worst_load <= limit and self.tpdo_phase_worst_seconds <= self.tpdo_wait_seconds

    @property
    def seconds(self) -> float:
        """Time on the wire per cycle without dynamic stuff bits."""
        kind = self.setup.kind
        return kind.seconds(self.cyclic.unstuffed) + self.heartbeats * kind.seconds(self.heartbeat.unstuffed)

    @property
    def worst_seconds(self) -> float:
        """Time on the wire per cycle with worst-case stuffing."""
        kind = self.setup.kind
        return kind.seconds(self.cyclic.worst) + self.heartbeats * kind.seconds(self.heartbeat.worst)

    @property
    def load(self) -> float:
        """Share of the cycle the wire is busy, without dynamic stuff bits."""
        return self.seconds / self.setup.period

    @property
    def worst_load(self) -> float:
        """Share of the cycle the wire is busy, with worst-case stuffing: what the limit is on."""
        return self.worst_seconds / self.setup.period


def bus_load(setup: BusSetup) -> BusLoad:
    """The load of one bus per cycle."""
    kind, drives = setup.kind, len(setup.joints)
    per_drive = sum((kind.frame(n) for n in setup.pdo_bytes), NO_FRAMES)
    tpdos = sum((kind.frame(n) for n in setup.pdo_bytes[setup.rpdo_count :]), NO_FRAMES)
    producers = ((setup.heartbeat_period, drives), (setup.master_heartbeat_period, 1))
    return BusLoad(
        setup=setup,
        cyclic=kind.frame(SYNC_BYTES) + per_drive * drives,
        frames=1 + len(setup.pdo_bytes) * drives,
        heartbeats=sum(count * setup.period / every for every, count in producers if every),
        heartbeat=kind.frame(HEARTBEAT_BYTES),
        tpdo_phase=kind.frame(SYNC_BYTES) + tpdos * drives,
    )


# --- the check and its ways out ----------------------------------------------------------

#: the worst-case load a bus may carry: the rest is for heartbeats landing in one cycle, EMCY,
#: and the drives' and master's own latency
DEFAULT_LIMIT = 0.8
#: the cycle rates the rig offers, Hz
CYCLE_RATES = (1000, 500, 250, 100)
#: CAN FD data rates a way out proposes (common controller and transceiver settings), bit/s
FD_DATA_RATES = (2_000_000, 5_000_000, 8_000_000)
#: the most drives one CANopen bus addresses
MAX_DRIVES = 127


def fits(setup: BusSetup, limit: float = DEFAULT_LIMIT) -> bool:
    return bus_load(setup).fits(limit)


def drives_that_fit(setup: BusSetup, limit: float = DEFAULT_LIMIT) -> int:
    """The most drives a bus of this kind carries at this period within the limit (0: not one)."""
    count = 0
    while count < MAX_DRIVES and fits(setup.with_drives(count + 1), limit):
        count += 1
    return count


def fewest_buses(setup: BusSetup, limit: float = DEFAULT_LIMIT) -> int | None:
    """How many buses of this kind the bus's drives need at this period (None: no number will do)."""
    most = drives_that_fit(setup, limit)
    return math.ceil(len(setup.joints) / most) if most else None


def highest_rate(setup: BusSetup, limit: float = DEFAULT_LIMIT) -> int | None:
    """The highest of CYCLE_RATES below the bus's own at which it fits (None: none)."""
    for rate in CYCLE_RATES:
        if rate * setup.period < 1 - 1e-9 and fits(replace(setup, period=1 / rate), limit):
            return rate
    return None


def fd_data_rate_that_fits(setup: BusSetup, limit: float = DEFAULT_LIMIT) -> int | None:
    """The lowest of FD_DATA_RATES above the bus's own data rate at which it fits as CAN FD at
    its nominal rate (None: none)."""
    kind = setup.kind
    for rate in FD_DATA_RATES:
        if rate > (kind.fd_data_rate or kind.bit_rate) and fits(
            replace(setup, kind=BusKind(kind.bit_rate, rate)), limit
        ):
            return rate
    return None


def percent(share: float) -> str:
    return f"{100 * share:.0f} %"


def refusal(setup: BusSetup, limit: float = DEFAULT_LIMIT) -> str | None:
    """None for a bus within the limit; otherwise the one line that refuses it: the bus, its
    joints, its load, and the ways out."""
    load = bus_load(setup)
    if load.fits(limit):
        return None
    ways = []
    buses = fewest_buses(setup, limit)
    if buses is not None and buses > 1:
        most = drives_that_fit(setup, limit)
        ways.append(f"split its joints over {buses} buses of this kind (at most {most} drives each)")
    if (data_rate := fd_data_rate_that_fits(setup, limit)) is not None:
        fd = replace(setup, kind=BusKind(setup.kind.bit_rate, data_rate))
        ways.append(f"use {fd.kind} ({percent(bus_load(fd).worst_load)})")
    if (slower := highest_rate(setup, limit)) is not None:
        at = bus_load(replace(setup, period=1 / slower))
        ways.append(f"cycle at {slower} Hz ({percent(at.worst_load)})")
    if not ways:
        fastest_fd, slowest = _rate(FD_DATA_RATES[-1]), CYCLE_RATES[-1]
        ways.append(f"none fits (one drive per bus, CAN FD up to {fastest_fd}, {slowest} Hz)")
    joints = ", ".join(f"{name} (node {node})" for name, node in setup.joints)
    if load.worst_load > limit:
        what = (
            f"would load {setup.kind} to {percent(load.worst_load)} at {1 / setup.period:g} Hz with "
            f"worst-case bit stuffing ({percent(load.load)} without), over the {percent(limit)} limit"
        )
    else:
        what = (
            f"on {setup.kind} at {1 / setup.period:g} Hz: the SYNC and their TPDOs take "
            f"{1e6 * load.tpdo_phase_worst_seconds:.0f} µs of wire with worst-case bit stuffing, past "
            f"the controller's {1e6 * load.tpdo_wait_seconds:.0f} µs wait for them "
            f"({percent(TPDO_WAIT_OF_PERIOD)} of the period)"
        )
    return f"bus {setup.bus}: joints {joints} {what}; ways out: {'; '.join(ways)}"


# --- the table docs/buses.md quotes ------------------------------------------------------

#: the shipped arms' drive counts (arms/): the paper's two-link, the PUMA 560's three axes, the UR5
SHIPPED_ARMS = (("paper two-link", 2), ("PUMA 560, 3 axes", 3), ("UR5", 6))
CLASSICAL_1M = BusKind(1_000_000)
FD_1M_5M = BusKind(1_000_000, 5_000_000)


def _row(arm: str, setup: BusSetup, limit: float) -> str:
    load = bus_load(setup)
    c = load.cyclic
    if setup.kind.brs:
        bits = f"{c.unstuffed.nominal} + {c.unstuffed.data} / {c.worst.nominal} + {c.worst.data}"
    else:
        bits = f"{c.unstuffed.total} / {c.worst.total}"
    ok = load.worst_load <= limit
    buses = fewest_buses(setup, limit)
    rate = round(1 / setup.period) if ok else highest_rate(setup, limit)
    return (
        f"| {arm} | {len(setup.joints)} | {setup.kind} | {load.frames} | {bits} | "
        f"{1e6 * load.seconds:.0f} / {1e6 * load.worst_seconds:.0f} | "
        f"{percent(load.load)} / {percent(load.worst_load)} | {'yes' if ok else 'no'} | "
        f"{buses if buses is not None else '-'} | {f'{rate} Hz' if rate else '-'} |"
    )


def table(
    heartbeat_period: float | None,
    master_heartbeat_period: float | None,
    kinds: tuple[BusKind, ...] = (CLASSICAL_1M, FD_1M_5M),
    period: float = 0.001,
    limit: float = DEFAULT_LIMIT,
    pdo_bytes: tuple[int, ...] = PDO_BYTES,
) -> str:
    """A Markdown table of the shipped arms on one bus each at this period, by kind and arm.
    Bits are nominal + data phase where the bus switches bit rate."""
    lines = [
        "| arm | drives | bus | frames per cycle | bits per cycle, unstuffed / worst "
        "| wire time per cycle, µs, unstuffed / worst | load, unstuffed / worst "
        f"| fits {percent(limit)} | buses needed | highest rate that fits |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for kind in kinds:
        for arm, drives in SHIPPED_ARMS:
            setup = BusSetup("can0", (), kind, period, heartbeat_period, master_heartbeat_period, pdo_bytes)
            lines.append(_row(arm, setup.with_drives(drives), limit))
    return "\n".join(lines)


def merged_tpdos() -> tuple[int, ...]:
    """The rig's PDO sizes with every TPDO in one (RPDO1, then TPDO1 + TPDO2): a mapping only
    CAN FD can carry, to see what FD gains when it also saves frames."""
    return (*PDO_BYTES[:RPDO_COUNT], sum(PDO_BYTES[RPDO_COUNT:]))


def rig_defaults() -> tuple[float | None, float | None]:
    """The drives' and the master's heartbeat periods the rig uses unless told, s."""
    # imported here: the budget itself needs neither the scenario nor the controller's options
    from rig.config import DrivesConfig
    from rig.controller.options import ControllerOptions

    drives_ms, master_ms = DrivesConfig().heartbeat_ms, ControllerOptions().heartbeat_ms
    return (drives_ms / 1000 or None, master_ms / 1000 or None)


def main() -> None:
    """Print the tables docs/buses.md quotes, at the rig's default heartbeat periods."""
    heartbeat, master = rig_defaults()
    mapping = ", ".join(f"{name} {size} bytes" for name, size in zip(PDO_NAMES, PDO_BYTES, strict=True))
    print(f"At 1 kHz, the rig's mapping ({mapping}), SYNC with its counter, heartbeats at their share:")
    print()
    print(table(heartbeat, master))
    print()
    print(f"CAN FD with the TPDOs merged into one ({merged_tpdos()[-1]} bytes), not the rig's mapping today:")
    print()
    print(table(heartbeat, master, kinds=(FD_1M_5M,), pdo_bytes=merged_tpdos()))


if __name__ == "__main__":
    main()
