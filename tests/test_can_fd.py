"""The rig on CAN FD: the paper's arm in lockstep through the emulator and the controller (one
process, virtual bus) runs exactly as on classical CAN, every frame on the wire is the FD frame
the bus budget counts, and the drives' EDS says FD where they are set to it."""

import canopen
import numpy as np
import pytest

from rig.config import load
from rig.drive import budget
from rig.drive.describe import eds
from rig.drive.frame import (
    CLASSICAL,
    EMCY,
    HEARTBEAT,
    RPDO1,
    SDO_RX,
    SDO_TX,
    SYNC,
    TPDO1,
    TPDO2,
    Frame,
    FrameFormat,
    function_code,
)
from rig.drive.transport import open_bus, to_frame, to_message
from rig.scenario import bus_kind, bus_setups, drive_settings
from tests.conftest import PAPER, ROOT
from tests.rig_helpers import OneProcessRig, mirrored

FD = "bus.fd_data_rate=2000000"
SHORT = "trial.duration=0.5"  # the paper's trial is 2 s: a quarter of it, two iterations
LAST = 1


def _run(scenario, sniff=False):
    """Iterations 0..LAST of AILC on a one-process rig: (summaries, traces, frames a third bus on
    the rig's virtual channel saw, if sniff)."""
    rig = OneProcessRig(scenario)
    sniffer = open_bus(f"virtual:{rig.buses[0].channel_id}", fd=bus_kind(scenario).fd) if sniff else None
    try:
        traces = [rig.run_iteration("AILC", i) for i in range(LAST + 1)]
        summaries = rig.controller.summaries[-(LAST + 1) :]
        frames = []
        while sniffer is not None and (msg := sniffer.recv(0.0)) is not None:
            frames.append(msg)
        return summaries, traces, frames
    finally:
        rig.close()
        if sniffer is not None:
            sniffer.shutdown()


def _outcome(s):
    """A summary but for its wall-clock timing statistics."""
    return (
        s.iteration,
        s.attempt,
        s.samples,
        s.aborted,
        s.reason,
        s.fault,
        s.kp,
        s.kd,
        s.max_e,
        s.rms_e,
        s.max_F,
        s.max_tau,
        s.rig_time,
        s.clock,
        s.timing.cycles,
        s.timing.missed_tpdo,
    )


@pytest.fixture(scope="module")
def runs():
    classical = mirrored(load(PAPER, [SHORT]), LAST)
    fd = mirrored(load(PAPER, [SHORT, FD]), LAST)
    assert bus_kind(classical).frame_format == (False, False)
    assert bus_kind(fd).frame_format == (True, True)  # 2 Mbit/s data phase over 1 Mbit/s: BRS
    return fd, _run(classical), _run(fd, sniff=True)


def test_a_lockstep_run_on_can_fd_equals_the_run_on_classical_can(runs):
    _, (classical, classical_traces, _), (fd, fd_traces, _) = runs
    assert [s.iteration for s in fd] == list(range(LAST + 1))
    assert all(not s.aborted for s in fd), [s.reason for s in fd]
    assert [_outcome(s) for s in fd] == [_outcome(s) for s in classical]
    for got, want in zip(fd_traces, classical_traces, strict=True):
        assert np.array_equal(got, want)


def test_every_frame_on_an_fd_bus_is_the_fd_frame_its_budget_counts(runs):
    scenario, _, (_, _, frames) = runs
    kind = bus_kind(scenario)
    (setup,) = bus_setups(scenario)
    assert frames, "the sniffer saw nothing"
    assert all(m.is_fd and m.bitrate_switch and not m.is_extended_id for m in frames)
    assert all(len(m.data) <= 8 for m in frames)  # CiA 301's payloads, in FD frames
    # each cycle's frames, from one SYNC to the next: the SYNC and every drive's PDOs once, as the
    # budget weighs them, and beside them only what it leaves out (heartbeats at their share;
    # SDO and EMCY, acyclic)
    pdos = (RPDO1, TPDO1, TPDO2)
    cyclic_ids = sorted([SYNC, *(code + node for node in scenario.nodes for code in pdos)])
    syncs = [i for i, m in enumerate(frames) if m.arbitration_id == SYNC]
    cycles = [frames[a:b] for a, b in zip(syncs, syncs[1:], strict=False)]
    assert len(cycles) >= scenario.samples * (LAST + 1) - 1  # the sniffer opened after bring-up
    counted = budget.bus_load(setup).cyclic
    for c in cycles:
        ours = [m for m in c if m.arbitration_id == SYNC or function_code(m.arbitration_id)[0] in pdos]
        assert sorted(m.arbitration_id for m in ours) == cyclic_ids
        assert sum((kind.frame(len(m.data)) for m in ours), budget.NO_FRAMES) == counted
        others = {function_code(m.arbitration_id)[0] for m in c if m not in ours}
        assert others <= {HEARTBEAT, SDO_TX, SDO_RX, EMCY}, others
    # TPDO1 is the largest: an FD frame of 8 data bytes, 29 + 97 bits unstuffed, 32 + 115 at worst
    tpdo1 = [m for m in frames if function_code(m.arbitration_id)[0] == TPDO1]
    assert tpdo1 and {len(m.data) for m in tpdo1} == {8}
    assert kind.frame(8) == budget.FrameLength(budget.Bits(29, 97), budget.Bits(32, 115))
    beats = [m for m in frames if function_code(m.arbitration_id)[0] == HEARTBEAT]
    assert beats and {len(m.data) for m in beats} == {budget.HEARTBEAT_BYTES}


def test_the_eds_of_a_drive_set_to_fd_says_so_and_the_classical_one_is_unchanged(tmp_path):
    fd = load(PAPER, [FD])
    (settings, *_) = drive_settings(fd, fd.sim.period)
    assert settings.fd_data_rate == 2_000_000
    text = eds(settings)
    path = tmp_path / "fd.eds"
    path.write_bytes(text.encode())
    od = canopen.import_od(str(path), node_id=1)
    assert "CAN FD: ISO 11898-1 FD frames in the base format, data phase at 2 Mbit/s" in od.comments
    assert "no CiA 1301 USDO" in od.comments
    assert od.device_information.allowed_baudrates == {
        r * 1000 for r in (10, 20, 50, 125, 250, 500, 800, 1000)
    }
    # the dictionary is the same: only the comment tells the two apart
    (classical, *_) = drive_settings(load(PAPER), fd.sim.period)
    assert classical.fd_data_rate is None
    assert eds(classical) == (ROOT / "schemas" / "rig_drive.eds").read_bytes().decode()
    assert [ln for ln in text.splitlines() if not ln.startswith(("Lines=", "Line2="))] == [
        ln for ln in eds(classical).splitlines() if not ln.startswith("Lines=")
    ]


def test_the_frame_format_follows_the_bus_kind_and_to_message_sends_in_it():
    assert budget.BusKind(1_000_000).frame_format == CLASSICAL
    assert budget.BusKind(1_000_000, 1_000_000).frame_format == FrameFormat(fd=True, brs=False)
    assert budget.BusKind(500_000, 2_000_000).frame_format == FrameFormat(fd=True, brs=True)
    sync = Frame(SYNC, b"\x01")
    for fmt in (CLASSICAL, FrameFormat(True, False), FrameFormat(True, True)):
        msg = to_message(sync, fmt)
        assert (msg.is_fd, msg.bitrate_switch, bytes(msg.data), msg.is_extended_id) == (*fmt, b"\x01", False)
        assert to_frame(msg) == sync  # received either way
