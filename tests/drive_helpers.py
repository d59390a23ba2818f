"""A scripted CANopen master for tests, driving a PlantEmulator core frame by frame."""

from __future__ import annotations

import numpy as np

from rig.arm.plant import planar2_vector as plant_vector
from rig.drive import nmt, pdo, sdo, sync
from rig.drive.cia402 import Command
from rig.drive.frame import Frame
from rig.drive.od import DataType, pack
from rig.plant_emulator.core import EmulatorConfig, PlantEmulator
from rig.vocabulary import Clock, Timing

P = (1.66, 0.42, 0.63, 3.75, 1.25)
MASTER = 127
STATE0 = np.array([0.2, 1.1, 0.3, -0.4])


def paper_plant(payload=0.0):
    return plant_vector(
        (1.0, 1.0),
        P,
        9.8,
        payload=payload,
        viscous=(2, 4),
        coulomb=(0.8, 0.1),
        disturbance_amplitude=(5, 5),
        disturbance_frequency=5.0,
    )


class ScriptedMaster:
    def __init__(
        self, timing=Timing.CIA402, clock=Clock.LOCKSTEP, plant=None, state=STATE0, ahead=False, **cfg
    ):
        """ahead: the core makes the next SYNC's physics step after each SYNC's answer, as the
        emulator process has it do (PlantEmulator.step_ahead)."""
        self.ahead = ahead
        self.em = PlantEmulator(
            EmulatorConfig(clock=clock, timing=timing, **cfg),
            paper_plant() if plant is None else plant,
            state,
        )
        self.now = 0.0
        self.log: list[Frame] = []  # everything the emulator sent
        self.counter = 0
        self.log += self.em.boot(self.now)

    def send(self, frame: Frame) -> list[Frame]:
        out = self.em.handle(frame, self.now)
        self.log += out
        if self.ahead and frame.can_id == sync.SYNC:
            self.em.step_ahead()
        return out

    def tick(self, dt=0.0) -> list[Frame]:
        self.now += dt
        out = self.em.tick(self.now)
        self.log += out
        return out

    def sdo_read(self, node, index, sub=0) -> sdo.Response:
        out = [f for f in self.send(sdo.upload_request(node, index, sub)) if f.can_id == 0x580 + node]
        assert len(out) == 1, out
        return sdo.decode_response(out[0].data)

    def sdo_write(self, node, index, sub, dtype: DataType, value) -> sdo.Response:
        out = self.send(sdo.download_request(node, index, sub, pack(dtype, value)))
        (resp,) = [sdo.decode_response(f.data) for f in out if f.can_id == 0x580 + node]
        return resp

    def bring_up(self, nodes=(1, 2), heartbeat_ms=0):
        for n in nodes:
            assert self.sdo_write(n, 0x6060, 0, DataType.INTEGER8, 10).kind == "download"
            if heartbeat_ms:
                v = (MASTER << 16) | heartbeat_ms
                assert self.sdo_write(n, 0x1016, 1, DataType.UNSIGNED32, v).kind == "download"
        self.send(nmt.encode_command(nmt.NmtCommand.START, 0))
        for cw in (Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION):
            for n in nodes:
                self.send(pdo.encode_rpdo1(n, cw, 0))

    def cycle(self, torques=(0, 0), nodes=(1, 2), cw=Command.ENABLE_OPERATION, dt=0.001):
        """SYNC, collect TPDOs, send RPDOs; returns {node: (tpdo1, tpdo2)} and all frames."""
        self.now += dt
        self.counter = sync.next_counter(self.counter)
        out = self.send(sync.encode(self.counter))
        out += self.tick()
        got = {}
        for n in nodes:
            t1 = [pdo.decode_tpdo1(f.data) for f in out if f.can_id == 0x180 + n and len(f.data) == 8]
            t2 = [pdo.decode_tpdo2(f.data) for f in out if f.can_id == 0x280 + n and len(f.data) == 4]
            got[n] = (t1[0] if t1 else None, t2[0] if t2 else None)
        for n, t in zip(nodes, torques, strict=True):
            self.send(pdo.encode_rpdo1(n, cw, t))
        return got, out
