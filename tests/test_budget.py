"""Each bus's bit budget (rig/drive/budget.py): frames counted by hand, the issue's table, the
refusal line, and properties.

No Python package found on PyPI computes CAN frame lengths (python-can, cantools and canopen do
not), so the independent checks here are: published figures (Linux's can_frame_bits() and its
constants, Davis et al. 2007), and a bit-level encoder written in this file (CRC-15, bit
stuffing) whose exact stuff counts must stay within the budget's worst case.
"""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.drive import budget as b
from rig.drive import sync
from rig.drive.budget import (
    CLASSICAL_1M,
    FD_1M_5M,
    Bits,
    BusKind,
    BusSetup,
    bus_load,
    classical_frame,
    fd_frame,
    refusal,
)
from rig.drive.pdo import encode_rpdo1, encode_tpdo1, encode_tpdo2

ROOT = Path(__file__).resolve().parents[1]


def drives(n: int) -> tuple[tuple[str, int], ...]:
    return tuple((f"j{i}", i) for i in range(1, n + 1))


# --- frames by hand ------------------------------------------------------------------------

# Classical base frame, n data bytes, bit by bit (ISO 11898-1:2015 §10.4.2):
#   SOF 1 + identifier 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 = 19      (stuffed)
#   data 8n                                                         (stuffed)
#   CRC sequence 15                                                 (stuffed)
#   CRC delimiter 1 + ACK slot 1 + ACK delimiter 1 + EOF 7 + intermission 3 = 13
# stuffed region L = 19 + 8n + 15 = 34 + 8n; worst-case stuff bits floor((L - 1) / 4)
#
#   n   L    unstuffed = L + 13   stuff = (L-1)//4   worst
#   0   34   47                   33//4 = 8          55
#   1   42   55   (the SYNC)      41//4 = 10         65
#   4   66   79   (RPDO1, TPDO2)  65//4 = 16         95
#   8   98   111  (TPDO1)         97//4 = 24         135
# Extended: 20 bits more in the stuffed region (SRR, IDE, 18-bit extension, RTR, r1, r0 in
# place of RTR, IDE, r0): L = 54 + 8n
#   0   54   67                   53//4 = 13         80
#   8   118  131                  117//4 = 29        160
CLASSICAL_BY_HAND = [
    (0, False, 47, 55),
    (1, False, 55, 65),
    (4, False, 79, 95),
    (8, False, 111, 135),
    (0, True, 67, 80),
    (8, True, 131, 160),
]


@pytest.mark.parametrize(("n", "extended", "unstuffed", "worst"), CLASSICAL_BY_HAND)
def test_classical_frames_by_hand(n, extended, unstuffed, worst):
    assert classical_frame(n, extended) == b.FrameLength(Bits(unstuffed), Bits(worst))


# CAN FD base frame, n data bytes, with BRS (nominal | data phase):
#   nominal: SOF 1 + identifier 11 + RRS 1 + IDE 1 + FDF 1 + res 1 + BRS 1 = 17
#            ACK slot 1 + ACK delimiter 1 + EOF 7 + intermission 3 = 12          -> 29
#   data:    ESI 1 + DLC 4 = 5, data 8n,
#            stuff count 4 + CRC 17 (n <= 16) | 21, fixed stuff bits 1 + (4 + CRC) // 4 = 6 | 7,
#            CRC delimiter 1                                     -> 5 + 8n + 28 | 33
#   (BRS and the CRC delimiter straddle the switch; together one nominal and one data bit)
# dynamic stuffing over SOF .. data: D = 22 + 8n bits, worst (D - 1) // 4 stuff bits, of which
# those after bits 5, 9, 13 (before BRS, bit 17) are nominal: 3.
#
#   n    D     data phase          stuff         worst nominal | data     total unstuffed | worst
#   0    22    5 + 0 + 28 = 33     21//4 = 5     32 | 33 + 2 = 35         62 | 67
#   8    86    5 + 64 + 28 = 97    85//4 = 21    32 | 97 + 18 = 115       126 | 147
#   12   118   5 + 96 + 28 = 129   117//4 = 29   32 | 129 + 26 = 155      158 | 187
#   64   534   5 + 512 + 33 = 550  533//4 = 133  32 | 550 + 130 = 680    579 | 712
# Without BRS every bit is at the nominal rate: the totals.
FD_BY_HAND = [
    (0, Bits(29, 33), Bits(32, 35)),
    (8, Bits(29, 97), Bits(32, 115)),
    (12, Bits(29, 129), Bits(32, 155)),
    (64, Bits(29, 550), Bits(32, 680)),
]


@pytest.mark.parametrize(("n", "unstuffed", "worst"), FD_BY_HAND)
def test_fd_frames_by_hand(n, unstuffed, worst):
    assert fd_frame(n, brs=True) == b.FrameLength(unstuffed, worst)
    assert fd_frame(n, brs=False) == b.FrameLength(Bits(unstuffed.total), Bits(worst.total))


def test_fd_frame_times_by_hand():
    """8 bytes at 1/5 Mbit/s: 29 µs + 97 / 5 µs = 48.4 µs, worst 32 + 115 / 5 = 55 µs.
    64 bytes at 500 kbit/s / 2 Mbit/s: 29 * 2 + 550 / 2 = 333 µs, worst 32 * 2 + 680 / 2 = 404 µs;
    the same without BRS: 579 * 2 = 1158 µs, worst 712 * 2 = 1424 µs."""
    eight = fd_frame(8)
    assert FD_1M_5M.seconds(eight.unstuffed) == pytest.approx(48.4e-6)
    assert FD_1M_5M.seconds(eight.worst) == pytest.approx(55e-6)
    slow = BusKind(500_000, 2_000_000)
    assert slow.seconds(fd_frame(64).unstuffed) == pytest.approx(333e-6)
    assert slow.seconds(fd_frame(64).worst) == pytest.approx(404e-6)
    no_brs = BusKind(500_000, 500_000)
    assert not no_brs.brs
    assert no_brs.seconds(no_brs.frame(64).unstuffed) == pytest.approx(1158e-6)
    assert no_brs.seconds(no_brs.frame(64).worst) == pytest.approx(1424e-6)


def test_fd_data_fields():
    assert b.fd_data_size(9) == 12 and b.fd_data_size(17) == 20 and b.fd_data_size(64) == 64
    assert FD_1M_5M.frame(9) == fd_frame(12)
    with pytest.raises(ValueError, match="0..64"):
        b.fd_data_size(65)
    with pytest.raises(ValueError, match="one of"):
        fd_frame(9)
    with pytest.raises(ValueError, match="0..8"):
        classical_frame(9)
    assert [b.fd_fixed_stuff_bits(n) for n in (16, 20)] == [6, 7]


# --- published figures --------------------------------------------------------------------


def test_published_classical_figures():
    """Davis, Burns, Bril, Lukkien (Real-Time Systems 35, 2007): an 8-byte frame takes at most
    135 bit times with an 11-bit identifier and 160 with a 29-bit one; Linux's
    CAN_FRAME_LEN_MAX (include/linux/can/length.h): 17 bytes for the longest classical frame
    without stuffing, intermission included (131 bits)."""
    assert classical_frame(8).worst.total == 135
    assert classical_frame(8, extended=True).worst.total == 160
    assert math.ceil(classical_frame(8, extended=True).unstuffed.total / 8) == 17


def test_published_fd_figures():
    """Linux's CANFD_FRAME_LEN_MAX: 75 bytes for the longest FD frame (extended, 64 bytes) without
    dynamic stuffing, fixed stuff bits and intermission included (598 bits)."""
    assert math.ceil(fd_frame(64, extended=True).unstuffed.total / 8) == 75


def _linux_can_frame_bits(is_fd: bool, is_eff: bool, bitstuffing: bool, data_len: int) -> int:
    """Linux's can_frame_bits(is_fd, is_eff, bitstuffing, intermission=true, data_len), its
    fields grouped as the kernel groups them (headers to the end of DLC, the CRC field with its
    delimiter, the 9-bit footer, the 3-bit intermission)."""
    header = {(False, False): 19, (False, True): 39, (True, False): 22, (True, True): 41}[is_fd, is_eff]

    def stuffed(n: int) -> int:
        return n + (n - 1) // 4 if bitstuffing else n

    if is_fd:
        crc_field = 28 if data_len <= 16 else 33
        return stuffed(header + 8 * data_len) + crc_field + 9 + 3
    return stuffed(header + 8 * data_len + 16) + 9 + 3


@pytest.mark.parametrize("extended", [False, True])
def test_every_length_agrees_with_linux(extended):
    for n in range(9):
        length = classical_frame(n, extended)
        assert length.unstuffed.total == _linux_can_frame_bits(False, extended, False, n)
        assert length.worst.total == _linux_can_frame_bits(False, extended, True, n)
    for n in b.FD_DATA_SIZES:
        length = fd_frame(n, extended=extended)
        assert length.unstuffed.total == _linux_can_frame_bits(True, extended, False, n)
        assert length.worst.total == _linux_can_frame_bits(True, extended, True, n)


# --- a bit-level encoder: exact stuff counts stay within the worst case --------------------


def _crc15(bits: list[int]) -> list[int]:
    """CAN's CRC-15 (x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1), MSB first."""
    crc = 0
    for bit in bits:
        feedback = bit ^ (crc >> 14) & 1
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= 0x4599
    return [(crc >> (14 - i)) & 1 for i in range(15)]


def _msb_first(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def _stuff_positions(bits: list[int]) -> list[int]:
    """The indices of the bits after which a transmitter inserts a stuff bit (5 equal bits in a
    row, the stuff bit counting as the first of the next run)."""
    positions, run, last = [], 0, -1
    for i, bit in enumerate(bits):
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:
            positions.append(i)
            last, run = 1 - bit, 1
    return positions


def _data_bits(data: bytes) -> list[int]:
    return [bit for byte in data for bit in _msb_first(byte, 8)]


def test_the_encoders_crc15_is_cans():
    """CRC-15/CAN's check value: 0x059E for the ASCII bytes "123456789"."""
    assert _crc15(_data_bits(b"123456789")) == _msb_first(0x059E, 15)


@settings(deadline=None, max_examples=300)
@given(can_id=st.integers(0, 0x7FF), data=st.binary(max_size=8))
def test_real_classical_frames_stay_within_the_worst_case(can_id, data):
    head = [0, *_msb_first(can_id, 11), 0, 0, 0, *_msb_first(len(data), 4), *_data_bits(data)]
    stuffed = head + _crc15(head)  # SOF .. CRC sequence
    length = classical_frame(len(data))
    assert len(stuffed) + b.CLASSICAL_UNSTUFFED_TAIL == length.unstuffed.total
    assert len(stuffed) + len(_stuff_positions(stuffed)) + 13 <= length.worst.total


@settings(deadline=None, max_examples=300)
@given(
    can_id=st.integers(0, 0x7FF),
    size=st.sampled_from(b.FD_DATA_SIZES),
    fill=st.binary(min_size=64, max_size=64),
)
def test_real_fd_frames_stay_within_the_worst_case_in_each_phase(can_id, size, fill):
    """FD's dynamic stuffing ends with the data field (the CRC field has fixed stuff bits), so
    SOF .. data is all that varies: SOF, identifier, RRS 0, IDE 0, FDF 1, res 0, BRS 1, ESI 0."""
    data = fill[:size]
    dynamic = [0, *_msb_first(can_id, 11), 0, 0, 1, 0, 1, 0, *_msb_first(b.FD_DATA_SIZES.index(size), 4)]
    dynamic += _data_bits(data)
    brs = 16  # index of BRS: a stuff bit after an earlier bit is sent at the nominal rate
    positions = _stuff_positions(dynamic)
    nominal_stuff = sum(1 for p in positions if p < brs)
    length = fd_frame(size)
    assert nominal_stuff <= length.worst.nominal - length.unstuffed.nominal
    assert len(positions) - nominal_stuff <= length.worst.data - length.unstuffed.data


# --- what the rig sends per cycle, and the issue's table -----------------------------------


def test_the_sizes_come_from_the_rigs_codecs():
    assert (
        len(encode_rpdo1(1, 0, 0).data),
        len(encode_tpdo1(1, 0, 0, 0).data),
        len(encode_tpdo2(1, 0).data),
    ) == b.PDO_BYTES
    assert b.PDO_BYTES == (4, 8, 4)
    assert b.SYNC_BYTES == len(sync.encode(sync.next_counter(0)).data) == 1
    assert b.HEARTBEAT_BYTES == 1


@pytest.mark.parametrize(
    ("n", "unstuffed_bits", "worst_bits"),
    [
        # per drive 79 + 111 + 79 = 269 (worst 95 + 135 + 95 = 325); SYNC 55 (worst 65)
        (2, 593, 715),  # the issue: about 59 % (72 %)
        (3, 862, 1040),  # about 86 % (over 100 %)
        (6, 1669, 2015),  # about 167 %
    ],
)
def test_the_issues_table(n, unstuffed_bits, worst_bits):
    load = bus_load(BusSetup("can0", drives(n), CLASSICAL_1M, 0.001))
    assert (load.cyclic.unstuffed, load.cyclic.worst) == (Bits(unstuffed_bits), Bits(worst_bits))
    assert load.frames == 1 + 3 * n
    assert load.load == pytest.approx(unstuffed_bits / 1000)
    assert load.worst_load == pytest.approx(worst_bits / 1000)


def test_heartbeats_count_at_their_share():
    """2 drives and the master at 100 ms, 1 kHz: 3 / 100 heartbeats per cycle, 55 bits each
    (65 worst)."""
    setup = BusSetup(
        "can0", drives(2), CLASSICAL_1M, 0.001, heartbeat_period=0.1, master_heartbeat_period=0.1
    )
    load = bus_load(setup)
    assert load.heartbeats == pytest.approx(0.03)
    assert load.seconds == pytest.approx((593 + 0.03 * 55) * 1e-6)
    assert load.worst_seconds == pytest.approx((715 + 0.03 * 65) * 1e-6)
    assert bus_load(BusSetup("can0", drives(2), CLASSICAL_1M, 0.001, 0, None)).heartbeats == 0


def test_fd_bus_by_hand():
    """2 drives at 1/5 Mbit/s: SYNC (1 byte) 29 | 41, RPDO1 and TPDO2 (4 bytes) 29 | 65, TPDO1
    (8 bytes) 29 | 97: 7 frames, 203 nominal + 41 + 2 * (65 + 97 + 65) = 495 data bits,
    203 µs + 99 µs = 302 µs."""
    load = bus_load(BusSetup("can0", drives(2), FD_1M_5M, 0.001))
    assert load.cyclic.unstuffed == Bits(203, 495)
    assert load.seconds == pytest.approx(302e-6)


def test_two_drives_with_one_node_id_are_refused():
    with pytest.raises(ValueError, match="bus can0: two drives with node id 2"):
        BusSetup("can0", (("a", 2), ("b", 2)), CLASSICAL_1M, 0.001)
    with pytest.raises(ValueError, match="1..127"):
        BusSetup("can0", (("a", 0),), CLASSICAL_1M, 0.001)
    with pytest.raises(ValueError, match="below the nominal"):
        BusKind(1_000_000, 500_000)


# --- the check -------------------------------------------------------------------------------


def test_the_refusal_line():
    """3 drives at 1 Mbit/s, 1 kHz: worst 1040 bits = 104 % (862 = 86 % without). Ways out: 2
    drives fit (715 bits, 72 %), so 2 buses; CAN FD at 1/2 Mbit/s, worst case: SYNC 32 nominal + 45 data
    bits, each drive 3 * 32 + (75 + 115 + 75); 3 drives: 320 µs + 840 / 2 µs = 740 µs = 74 %; 500 Hz: 1040 of 2000 = 52 %."""
    setup = BusSetup("can0", (("shoulder", 1), ("elbow", 2), ("wrist", 3)), CLASSICAL_1M, 0.001)
    assert refusal(setup) == (
        "bus can0: joints shoulder (node 1), elbow (node 2), wrist (node 3) would load classical CAN "
        "at 1 Mbit/s to 104 % at 1000 Hz with worst-case bit stuffing (86 % without), over the 80 % "
        "limit; ways out: split its joints over 2 buses of this kind (at most 2 drives each); use CAN "
        "FD at 1/2 Mbit/s (74 %); cycle at 500 Hz (52 %)"
    )
    assert refusal(setup, limit=1.1) is None
    assert refusal(BusSetup("can0", drives(2), CLASSICAL_1M, 0.001)) is None


def test_the_tpdo_phase_by_hand():
    """The paper's two drives at 1 Mbit/s: SYNC (1 byte) 55 bits, 65 worst; TPDO1 (8) 111, 135;
    TPDO2 (4) 79, 95. SYNC and four TPDOs: 55 + 2 (111 + 79) = 435 bits, 65 + 2 (135 + 95) = 525
    worst; a heartbeat (1 byte, 65 worst) may land among them: 590 µs against a wait of 800."""
    load = bus_load(BusSetup("can0", drives(2), CLASSICAL_1M, 0.001))
    assert (load.tpdo_phase.unstuffed.total, load.tpdo_phase.worst.total) == (435, 525)
    assert load.tpdo_phase_worst_seconds == pytest.approx(525e-6)  # no heartbeats counted
    beating = bus_load(BusSetup("can0", drives(2), CLASSICAL_1M, 0.001, 0.1, 0.1))
    assert beating.tpdo_phase_worst_seconds == pytest.approx(590e-6)
    assert beating.tpdo_wait_seconds == pytest.approx(800e-6)


def test_a_tpdo_phase_past_the_controllers_wait_is_refused_within_the_load_limit():
    """A drive sending three 8-byte TPDOs for a 1-byte RPDO at 1750 Hz on 1 Mbit/s: 94 % worst,
    under a 100 % limit, but SYNC 65 + 3 * 135 = 470 µs of TPDOs against the 80 % wait of 457 µs.
    (With the rig's mapping, RPDO 4 bytes and TPDOs 8 + 4, the load limit always binds first: the
    TPDO phase is about three quarters of the cycle's traffic.)"""
    setup = BusSetup("can0", (("j1", 1),), CLASSICAL_1M, 1 / 1750, pdo_bytes=(1, 8, 8, 8), rpdo_count=1)
    load = bus_load(setup)
    assert load.worst_load <= 1.0 and load.tpdo_phase.worst.total == 65 + 3 * 135
    assert refusal(setup, limit=1.0) == (
        "bus can0: joints j1 (node 1) on classical CAN at 1 Mbit/s at 1750 Hz: the SYNC and their "
        "TPDOs take 470 µs of wire with worst-case bit stuffing, past the controller's 457 µs wait "
        "for them (80 % of the period); ways out: use CAN FD at 1/2 Mbit/s (66 %); cycle at 1000 Hz "
        "(54 %)"
    )
    assert not b.fits(setup, 1.0)
    assert b.fits(dataclasses.replace(setup, period=0.001), 1.0)


@pytest.mark.parametrize("rate", b.CYCLE_RATES)
@pytest.mark.parametrize("kind", [CLASSICAL_1M, FD_1M_5M], ids=str)
def test_with_the_rigs_mapping_the_load_limit_binds_before_the_tpdo_phase(rate, kind):
    for n in range(1, 40):
        load = bus_load(BusSetup("can0", drives(n), kind, 1 / rate, 0.1, 0.1))
        if load.worst_load <= 1.0:
            assert load.tpdo_phase_worst_seconds <= load.tpdo_wait_seconds, n


def test_six_drives_on_fd_need_more_than_fd():
    """With three frames per drive FD saves data bits but not the 32 nominal bits of each frame:
    6 drives at 1/5 Mbit/s are 94 % worst case, and even 8 Mbit/s leaves 81 %."""
    line = refusal(BusSetup("arm", drives(6), CLASSICAL_1M, 0.001))
    assert line is not None
    assert "split its joints over 3 buses of this kind (at most 2 drives each)" in line
    assert "cycle at 250 Hz (50 %)" in line
    assert "CAN FD" not in line.split("ways out")[1]
    fd = BusSetup("arm", drives(6), BusKind(1_000_000, 8_000_000), 0.001)
    assert bus_load(fd).worst_load == pytest.approx(0.812375)
    assert b.fewest_buses(dataclasses.replace(fd, kind=FD_1M_5M)) == 2


def test_a_bus_nothing_saves():
    line = refusal(BusSetup("slow", (("a", 1),), BusKind(10_000), 0.001))
    assert line is not None and line.endswith(
        "ways out: none fits (one drive per bus, CAN FD up to 8 Mbit/s, 100 Hz)"
    )


# --- properties ------------------------------------------------------------------------------


@given(n=st.integers(0, 7), extended=st.booleans())
def test_classical_grows_with_bytes_and_stuffing_adds_at_most_a_quarter(n, extended):
    shorter, longer = classical_frame(n, extended), classical_frame(n + 1, extended)
    assert shorter.unstuffed.total < longer.unstuffed.total and shorter.worst.total < longer.worst.total
    stuffed_region = b.CLASSICAL_STUFFED[extended] + 8 * n
    assert 0 < shorter.worst.total - shorter.unstuffed.total <= stuffed_region / 4


@given(
    i=st.integers(0, len(b.FD_DATA_SIZES) - 2),
    nominal=st.integers(10_000, 1_000_000),
    factor=st.integers(1, 10),
    brs=st.booleans(),
)
def test_fd_grows_with_bytes_and_brs_is_never_slower(i, nominal, factor, brs):
    data_rate = nominal * factor
    small, big = b.FD_DATA_SIZES[i], b.FD_DATA_SIZES[i + 1]
    assert fd_frame(small, brs).worst.total < fd_frame(big, brs).worst.total
    for n in (small, big):
        for count in ("unstuffed", "worst"):
            with_brs = getattr(fd_frame(n, True), count).seconds(nominal, data_rate)
            without = getattr(fd_frame(n, False), count).seconds(nominal)
            assert with_brs <= without + 1e-15


@settings(deadline=None)  # pure arithmetic: a loaded host's pause is not a slow example
@given(n=st.integers(1, 40), fd=st.booleans(), rate=st.sampled_from(b.CYCLE_RATES))
def test_load_grows_with_drives_and_the_fit_is_the_edge(n, fd, rate):
    kind = FD_1M_5M if fd else CLASSICAL_1M
    setup = BusSetup("can0", drives(n), kind, 1 / rate, 0.1, 0.1)
    load, more = bus_load(setup), bus_load(setup.with_drives(n + 1))
    assert load.load < load.worst_load and load.worst_load < more.worst_load
    most = b.drives_that_fit(setup)
    assert b.fits(setup.with_drives(most)) or most == 0
    assert not b.fits(setup.with_drives(most + 1))
    assert (b.refusal(setup) is None) == (n <= most)


# --- the doc and the module ------------------------------------------------------------------


def test_the_doc_quotes_the_code():
    doc = (ROOT / "docs" / "buses.md").read_text()
    heartbeat, master = b.rig_defaults()
    assert b.table(heartbeat, master) in doc
    assert b.table(heartbeat, master, kinds=(FD_1M_5M,), pdo_bytes=b.merged_tpdos()) in doc
    paper = bus_load(BusSetup("can0", drives(2), CLASSICAL_1M, 0.001))
    tpdos, tpdos_worst = paper.tpdo_phase.unstuffed.total, paper.tpdo_phase.worst.total
    assert f"{tpdos} µs of wire ({tpdos_worst} µs with worst-case stuffing)" in " ".join(doc.split())


def test_the_budget_is_pure():
    """No clocks, sockets or files: what the import graph test asks of the pure core."""
    tree = ast.parse((ROOT / "rig" / "drive" / "budget.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert {m.split(".")[0] for m in imported} <= {"__future__", "math", "dataclasses", "rig"}


def test_a_realtime_set_up_over_its_bus_budget_is_refused_in_one_line_before_anything_starts(tmp_path):
    """The PUMA's three drives on one classical 1 Mbit/s bus at 1 kHz (104 % with worst-case
    stuffing): `rig up` and `rig controller` refuse it in realtime, naming the bus, its joints and
    the ways out, before a process or a bus is opened; lockstep runs it and says so."""
    import subprocess
    import sys

    from tests.conftest import PAPER

    puma = str(PAPER.parent / "puma560-3.toml")

    def rig(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "rig.cli", *args],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )

    for cmd in (["up", "--out", str(tmp_path / "r.mcap")], ["controller", "--no-zenoh"]):
        r = rig(*cmd, "--scenario", puma, "--clock", "realtime", "--can", "virtual:budget")
        assert r.returncode == 1, r.stdout + r.stderr
        (line,) = r.stderr.strip().splitlines()
        assert "bus can: joints joint1 (node 1), joint2 (node 2), joint3 (node 3)" in line, line
        assert "104 %" in line and "cycle at 500 Hz" in line and "2 buses" in line, line
        assert "Traceback" not in r.stderr and not list(tmp_path.glob("*.mcap")), r.stderr
    # what the paper's two drives take of the same bus, said where the rig starts
    from rig.cli.common import buses_fit
    from rig.config import load

    (said,) = buses_fit(load(PAPER), "realtime")
    assert said.startswith("bus can: joint1 (1), joint2 (2) on classical CAN at 1 Mbit/s at 1000 Hz: 72 %")
    lockstep = buses_fit(load(puma), "lockstep")
    assert len(lockstep) == 2 and lockstep[1].startswith("  (a realtime run would be refused: bus can:")
