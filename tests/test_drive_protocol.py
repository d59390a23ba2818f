"""CANopen codecs, the CiA 402 state machine and the drive's object dictionary."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rig.drive import emcy, nmt, pdo, sdo, sync
from rig.drive.cia402 import Command, PowerState, PowerStateMachine, state_from_statusword
from rig.drive.od import DataType, DriveSettings, ObjectDictionary, SdoError, drive_objects, pack
from rig.drive.sdo import AbortCode

i16 = st.integers(-(2**15), 2**15 - 1)
u16 = st.integers(0, 2**16 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
node = st.integers(1, 127)


@given(node, u16, i16)
def test_rpdo1_roundtrip(n, cw, torque):
    f = pdo.encode_rpdo1(n, cw, torque)
    assert f.can_id == 0x200 + n and len(f.data) == 4
    assert pdo.decode_rpdo1(f.data) == (cw, torque)


@given(node, u16, i32, i16, i32)
def test_tpdo_roundtrip(n, sw, pos, torque, vel):
    f1, f2 = pdo.encode_tpdo1(n, sw, pos, torque), pdo.encode_tpdo2(n, vel)
    assert (f1.can_id, f2.can_id) == (0x180 + n, 0x280 + n)
    assert pdo.decode_tpdo1(f1.data) == (sw, pos, torque)
    assert pdo.decode_tpdo2(f2.data) == (vel,)


@pytest.mark.parametrize("decode,n", [(pdo.decode_rpdo1, 4), (pdo.decode_tpdo1, 8), (pdo.decode_tpdo2, 4)])
def test_pdo_wrong_length_is_an_error_naming_the_pdo(decode, n):
    for bad in (n - 1, n + 1, 0):
        with pytest.raises(ValueError, match=f"must have {n} bytes, got {bad}"):
            decode(bytes(bad))


def test_pdo_layout_is_little_endian_as_canopen():
    assert pdo.encode_tpdo1(1, 0x1237, -2, 300).data == bytes.fromhex("3712feffffff2c01")


@given(node, st.integers(0, 0xFFFF), st.integers(0, 255), st.binary(max_size=5))
def test_emcy_roundtrip(n, code, reg, vendor):
    f = emcy.encode(n, code, reg, vendor)
    e = emcy.decode(f.data)
    assert f.can_id == 0x80 + n and (e.code, e.register) == (code, reg)
    assert e.vendor == vendor.ljust(5, b"\0")


def test_nmt_sync_heartbeat():
    assert nmt.encode_command(nmt.NmtCommand.START, 0).data == b"\x01\x00"
    assert nmt.decode_command(b"\x81\x05") == (nmt.NmtCommand.RESET_NODE, 5)
    with pytest.raises(ValueError, match="unknown NMT command 0x03"):
        nmt.decode_command(b"\x03\x01")
    assert nmt.encode_heartbeat(3, nmt.NmtState.OPERATIONAL) == (0x703, b"\x05")
    assert nmt.decode_heartbeat(b"\x7f") == nmt.NmtState.PRE_OPERATIONAL
    assert sync.encode(7) == (0x80, b"\x07") and sync.decode(b"") is None
    assert [sync.next_counter(c) for c in (1, 239, 240)] == [2, 240, 1]
    for bad in (b"\x00", b"\xf1", b"\x01\x02"):
        with pytest.raises(ValueError):
            sync.decode(bad)


@given(node, st.integers(0, 0xFFFF), st.integers(0, 255), st.binary(min_size=1, max_size=4))
def test_sdo_expedited_roundtrip(n, index, sub, data):
    req = sdo.decode_request(sdo.download_request(n, index, sub, data).data)
    assert (req.kind, req.index, req.sub, req.data) == ("download", index, sub, data)
    req = sdo.decode_request(sdo.upload_request(n, index, sub).data)
    assert (req.kind, req.index, req.sub) == ("upload", index, sub)
    resp = sdo.decode_response(sdo.upload_response(n, index, sub, data).data)
    assert (resp.kind, resp.data) == ("upload", data)
    assert sdo.decode_response(sdo.download_response(n, index, sub).data).kind == "download"
    a = sdo.decode_response(sdo.abort(n, index, sub, AbortCode.NO_OBJECT).data)
    assert (a.kind, a.abort_code) == ("abort", 0x06020000)


def test_sdo_command_bytes_are_the_standard_ones():
    assert sdo.upload_request(1, 0x6041, 0).data[0] == 0x40
    assert [sdo.download_request(1, 0x1017, 0, bytes(n)).data[0] for n in (1, 2, 3, 4)] == [
        0x2F,
        0x2B,
        0x27,
        0x23,
    ]
    assert [sdo.upload_response(1, 0x1017, 0, bytes(n)).data[0] for n in (1, 2, 3, 4)] == [
        0x4F,
        0x4B,
        0x47,
        0x43,
    ]
    with pytest.raises(sdo.UnsupportedRequestError):
        sdo.decode_request(bytes([0x21, 0x00, 0x20, 0, 9, 0, 0, 0]))  # segmented download
    assert "no object" in sdo.describe_abort(0x06020000)


def walk(psm, *cws):
    return [psm.controlword(c) for c in cws]


def test_power_state_machine_to_operation_enabled_and_back():
    psm = PowerStateMachine()
    assert psm.state == PowerState.SWITCH_ON_DISABLED and not psm.torque_enabled
    states = walk(psm, Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION)
    assert states == [PowerState.READY_TO_SWITCH_ON, PowerState.SWITCHED_ON, PowerState.OPERATION_ENABLED]
    assert psm.torque_enabled
    assert walk(psm, Command.DISABLE_OPERATION) == [PowerState.SWITCHED_ON]  # 5
    assert walk(psm, Command.ENABLE_OPERATION, Command.QUICK_STOP) == [
        PowerState.OPERATION_ENABLED,
        PowerState.QUICK_STOP_ACTIVE,
    ]
    assert not psm.torque_enabled
    assert walk(psm, Command.DISABLE_VOLTAGE) == [PowerState.SWITCH_ON_DISABLED]
    assert walk(psm, Command.SHUTDOWN, Command.ENABLE_OPERATION) == [
        PowerState.READY_TO_SWITCH_ON,
        PowerState.OPERATION_ENABLED,
    ]


def test_statusword_decodes_to_the_same_state_for_every_state():
    psm = PowerStateMachine()
    seen = set()
    shutdown, switch_on, enable = Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION
    for cws in (
        [],
        [shutdown],
        [shutdown, switch_on],
        [shutdown, enable],
        [shutdown, enable, Command.QUICK_STOP],
    ):
        psm = PowerStateMachine()
        walk(psm, *cws)
        assert state_from_statusword(psm.statusword) == psm.state
        seen.add(psm.state)
    psm.fault()
    assert state_from_statusword(psm.statusword) == PowerState.FAULT
    assert psm.statusword & 0x4F == 0x08
    assert len(seen) == 5


_CONTROLWORDS = st.sampled_from([0x00, 0x02, 0x06, 0x07, 0x0B, 0x0F, 0x80, 0x86, 0x8F, 0x1F])
_PSM_STEPS = st.lists(
    st.one_of(
        _CONTROLWORDS.map(lambda cw: ("controlword", cw)),
        st.just(("fault", None)),
        st.sampled_from(list(PowerState)).map(lambda s: ("set", s)),  # as a drive overrides it
    ),
    max_size=40,
)


@given(_PSM_STEPS)
def test_a_controlword_given_again_leads_where_applying_it_leads(steps):
    """controlword() returns at once for the controlword it had last in the state that leaves
    as it is; beside a machine that applies every one in full, never another state."""
    fast, full = PowerStateMachine(), PowerStateMachine()
    for what, x in steps:
        if what == "controlword":
            got = fast.controlword(x)
            full.state = want = full._apply(x)
            assert got is want and fast.state is full.state and fast.warning == full.warning
        elif what == "fault":
            fast.fault()
            full.fault()
        else:
            fast.state = full.state = x


def test_fault_reset_needs_a_rising_edge_of_bit_7():
    psm = PowerStateMachine()
    walk(psm, Command.SHUTDOWN, Command.ENABLE_OPERATION)
    psm.fault()
    # no command leaves fault
    assert walk(psm, Command.ENABLE_OPERATION, Command.SHUTDOWN) == [PowerState.FAULT] * 2
    assert walk(psm, Command.FAULT_RESET) == [PowerState.SWITCH_ON_DISABLED]
    psm.fault()
    assert walk(psm, Command.FAULT_RESET) == [PowerState.FAULT]  # bit 7 was already high: no edge
    assert walk(psm, 0x00, Command.FAULT_RESET) == [PowerState.FAULT, PowerState.SWITCH_ON_DISABLED]


def test_object_dictionary_access_rules():
    od = ObjectDictionary(drive_objects(3, DriveSettings(rated_torque_mNm=50_000)))
    assert od.read(0x6076, 0) == pack(DataType.UNSIGNED32, 50_000)
    assert od[0x1400, 1] == 0x203 and od[0x1A00, 0] == 3 and od[0x1A00, 2] == 0x60640020
    assert od[0x6502] & (1 << 9)  # CST supported
    for index, sub, data, code in [
        (0x5000, 0, b"\0", AbortCode.NO_OBJECT),
        (0x1018, 9, b"\0", AbortCode.NO_SUBINDEX),
        (0x6041, 0, b"\0\0", AbortCode.READ_ONLY),
        (0x6072, 0, b"\0", AbortCode.LENGTH_MISMATCH),
        (0x6072, 0, pack(DataType.UNSIGNED16, 40000), AbortCode.VALUE_TOO_HIGH),
        (0x6076, 0, pack(DataType.UNSIGNED32, 0), AbortCode.VALUE_TOO_LOW),
    ]:
        with pytest.raises(SdoError) as exc:
            if data is None:
                od.read(index, sub)
            od.decode_write(index, sub, data, operation_enabled=False)
        assert exc.value.code == code, (hex(index), sub)
    with pytest.raises(SdoError) as exc:
        od.decode_write(0x6076, 0, pack(DataType.UNSIGNED32, 1000), operation_enabled=True)
    assert exc.value.code == AbortCode.DEVICE_STATE
    assert od.decode_write(0x1017, 0, pack(DataType.UNSIGNED16, 50), operation_enabled=True) == 50
