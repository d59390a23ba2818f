"""The CANopen objects the rig uses, by name: one table for the drive, the controller, the
probe and the device files, so code says `Obj.STATUSWORD` where the wire says 0x6041.

Each name is the object's CiA 301 / CiA 402 name (its ParameterName in the EDS, upper case),
so `Obj.STATUSWORD` is what `canopen` spells `node.sdo["Statusword"]`. Members are ints:
they go on the wire and into the generated files as the plain indices.
"""

from __future__ import annotations

from enum import IntEnum


class Obj(IntEnum):
    """Object indices (sub-indices are the plain numbers beside them)."""

    # CiA 301 communication profile
    DEVICE_TYPE = 0x1000
    ERROR_REGISTER = 0x1001
    PRE_DEFINED_ERROR_FIELD = 0x1003
    COMMUNICATION_CYCLE_PERIOD = 0x1006
    CONSUMER_HEARTBEAT_TIME = 0x1016
    PRODUCER_HEARTBEAT_TIME = 0x1017
    IDENTITY_OBJECT = 0x1018
    RPDO1_COMMUNICATION_PARAMETER = 0x1400
    RPDO1_MAPPING_PARAMETER = 0x1600
    TPDO1_COMMUNICATION_PARAMETER = 0x1800
    TPDO2_COMMUNICATION_PARAMETER = 0x1801
    TPDO1_MAPPING_PARAMETER = 0x1A00
    TPDO2_MAPPING_PARAMETER = 0x1A01
    # manufacturer-specific: the emulated drive's own
    MAX_JOINT_VELOCITY = 0x2000
    SYNC_LOSS_TOLERANCE = 0x2001
    # CiA 402 drive profile
    ERROR_CODE = 0x603F
    CONTROLWORD = 0x6040
    STATUSWORD = 0x6041
    MODES_OF_OPERATION = 0x6060
    MODES_OF_OPERATION_DISPLAY = 0x6061
    POSITION_ACTUAL_VALUE = 0x6064
    VELOCITY_ACTUAL_VALUE = 0x606C
    TARGET_TORQUE = 0x6071
    MAX_TORQUE = 0x6072
    MOTOR_RATED_TORQUE = 0x6076
    TORQUE_ACTUAL_VALUE = 0x6077
    SOFTWARE_POSITION_LIMIT = 0x607D
    POLARITY = 0x607E
    POSITION_ENCODER_RESOLUTION = 0x608F
    GEAR_RATIO = 0x6091
    SUPPORTED_DRIVE_MODES = 0x6502

    @property
    def hex(self) -> str:
        """The index as people and tools write it, e.g. 0x6041."""
        return f"0x{self:04X}"


#: CiA 301's manufacturer-specific area of the dictionary
MANUFACTURER_SPECIFIC = range(0x2000, 0x6000)
