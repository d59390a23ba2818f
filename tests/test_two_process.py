"""The emulator as its own OS process, over the loopback fallback transport."""

import signal
import time

import pytest

from rig.drive import pdo
from rig.drive.cia402 import PowerState, state_from_statusword
from rig.drive.master import Master
from rig.drive.nmt import NmtCommand
from rig.drive.od import DataType
from rig.drive.transport import open_bus
from tests.procs import REALTIME, SLOW, kill_left, start, stop


def wait_for_boot(master, nodes=(1, 2), timeout=60.0 * SLOW):
    seen = set()
    deadline = time.monotonic() + timeout
    while seen != set(nodes) and time.monotonic() < deadline:
        f = master.recv(0.5)
        if f is not None and f.can_id in (0x700 + n for n in nodes):
            seen.add(f.can_id - 0x700)
    return seen


@pytest.mark.parametrize("clock", ["lockstep", REALTIME])
@pytest.mark.can
def test_scripted_master_drives_the_emulator_process(clock, can_spec):
    spec = can_spec
    bus = open_bus(spec)
    p = start("emulator", "--can", spec, "--no-zenoh", "--clock", clock)
    try:
        master = Master(bus)
        assert wait_for_boot(master) == {1, 2}, "no heartbeat from the emulator process"
        assert master.read(1, 0x6502, 0, DataType.UNSIGNED32, timeout=0.5 * SLOW) & (1 << 9)
        for n in (1, 2):
            master.write(n, 0x6060, 0, DataType.INTEGER8, 10, timeout=0.5 * SLOW)
            # this test's master paces SYNC with time.sleep, not in real time: allow 100 periods
            master.write(n, 0x2001, 0, DataType.UNSIGNED8, 100, timeout=0.5 * SLOW)
        master.send_nmt(NmtCommand.START)
        for cw in (0x06, 0x07, 0x0F):
            for n in (1, 2):
                master.send(pdo.encode_rpdo1(n, cw, 0))
        positions, missing = [], 0
        for _ in range(300):
            t0 = time.monotonic()
            master.send_sync()
            got = {}
            while len(got) < 4:
                f = master.recv(0.2 * SLOW)
                if f is None:
                    missing += 1
                    break
                if f.can_id in (0x181, 0x182, 0x281, 0x282):
                    got[f.can_id] = f.data
            if 0x181 in got:
                t1 = pdo.decode_tpdo1(got[0x181])
                assert state_from_statusword(t1.statusword) == PowerState.OPERATION_ENABLED
                positions.append(t1.position)
            # hold joint 1 up against gravity a little, joint 2 free
            for n, torque in ((1, 300), (2, 0)):
                master.send(pdo.encode_rpdo1(n, 0x0F, torque))
            if clock == "realtime":
                time.sleep(max(0.0, 0.001 - (time.monotonic() - t0)))
        assert missing == 0
        assert len(set(positions)) > 100  # the arm moves
        code, out = stop(p, signal.SIGINT)
        assert code == 0, out
        assert "rig emulator: stopped" in out and "frames in" in out
    finally:
        kill_left(p)
        bus.shutdown()


@pytest.mark.can
def test_sigterm_stops_the_emulator_cleanly(can_spec):
    spec = can_spec
    p = start("emulator", "--can", spec, "--no-zenoh")
    bus = open_bus(spec)
    try:
        assert wait_for_boot(Master(bus)) == {1, 2}
        code, out = stop(p, signal.SIGTERM)
        assert code == 0 and "stopped" in out, out
    finally:
        bus.shutdown()
