"""Back-to-back tests of the CAN transport, written once: they run on the loopback fallback
here and on socketcan:vcan0 inside the VM (CAN_TRANSPORT), as python-can's own do."""

import itertools
import json
import os
import random
import shutil
import socket
import struct
import subprocess
import sys
import time

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.controller.process import controller_filters
from rig.drive.frame import CLASSICAL, Frame, FrameFormat
from rig.drive.transport import (
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    CANFD_BRS,
    CANFD_FDF,
    FD_LENGTHS,
    FdUnsupportedError,
    LoopbackBus,
    base_frames,
    classical_datagram,
    decode_wire,
    encode_frame,
    encode_wire,
    frame_sender,
    frame_source,
    open_bus,
    send_all,
    socketcan_fd_refusal,
    split_datagram,
    to_frame,
    to_message,
    unpack_datagram,
    wire_frame,
    wire_message,
)
from tests.conftest import PAPER, ROOT
from tests.procs import SLOW, free_port

pytestmark = pytest.mark.can


@pytest.fixture
def pair(can_spec):
    a, b = open_bus(can_spec), open_bus(can_spec)
    time.sleep(0.05)
    yield a, b
    a.shutdown()
    b.shutdown()


def drain(bus):
    while bus.recv(0.05) is not None:
        pass


def test_frames_arrive_intact_with_every_length(pair):
    a, b = pair
    drain(b)
    rng = random.Random(5)
    sent = [
        can.Message(
            arbitration_id=rng.randrange(0x800),
            data=bytes(rng.randrange(256) for _ in range(n)),
            is_extended_id=False,
        )
        for n in range(9)
    ]
    for msg in sent:
        a.send(msg)
    for msg in sent:
        got = b.recv(2.0)
        assert got is not None, "frame lost"
        assert (got.arbitration_id, got.dlc, bytes(got.data), got.is_extended_id) == (
            msg.arbitration_id,
            msg.dlc,
            bytes(msg.data),
            False,
        )


def test_a_bus_does_not_receive_its_own_frames(pair):
    a, b = pair
    a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    assert b.recv(2.0) is not None
    assert a.recv(0.2) is None


#: what the controller consumes (TPDOs, EMCY, SDO answers) and supervises (rig.drive.buswatch),
#: among frames of other drives' COB-IDs
WANTED = [0x181, 0x282, 0x81, 0x582, 0x701, 0x77F, 0x709, 0x201, 0x080, 0x601, 0x402, 0x000]
UNWANTED = [0x183, 0x203, 0x603, 0x583, 0x083]


def _send_messages(bus, ids):
    for cid in ids:
        bus.send(can.Message(arbitration_id=cid, data=b"\x00", is_extended_id=False))


def _recv_messages(bus):
    got = []
    while (msg := bus.recv(0.5)) is not None:
        got.append(msg.arbitration_id)
    return got


def _send_frames(bus, ids):
    frame_sender(bus)([Frame(cid, b"\x00") for cid in ids])


def _recv_frames(bus):
    source, got = frame_source(bus), []
    while (f := source.recv_frame(0.5)) is not None:
        got.append(f.can_id)
    return got


@pytest.mark.parametrize("send,recv", [(_send_messages, _recv_messages), (_send_frames, _recv_frames)])
def test_filters_pass_only_what_the_controller_consumes(can_spec, send, recv):
    """As python-can's messages and as the protocol code's frames; the loopback bus counts what
    its filters dropped (the foreign traffic a kernel filter would hide)."""
    ctl, other = open_bus(can_spec), open_bus(can_spec)
    try:
        ctl.set_filters(controller_filters((1, 2)))
        time.sleep(0.05)
        send(other, UNWANTED[:4] + WANTED + UNWANTED[4:])
        assert recv(ctl) == WANTED
        if isinstance(ctl, LoopbackBus):
            assert ctl.filtered == len(UNWANTED)
    finally:
        ctl.shutdown()
        other.shutdown()


def test_a_burst_at_the_rig_rate_is_not_lost_or_reordered(pair):
    a, b = pair
    drain(b)
    n = 2000
    for i in range(n):
        a.send(can.Message(arbitration_id=0x181, data=i.to_bytes(2, "little"), is_extended_id=False))
        if i % 7 == 6:
            time.sleep(0.0005)  # the rig's 7 frames per cycle, at up to 2 kHz
    got = []
    while len(got) < n and (msg := b.recv(2.0)) is not None:
        got.append(int.from_bytes(msg.data, "little"))
    assert got == list(range(n))


#: the short run of the rig up tests below: three trials of 300 cycles
SHORT = ["trial.duration=0.3", "iterations.last=2", "iterations.report=[1]"]


def _twin_numbers(*overrides: str) -> dict[int, tuple]:
    """What `rig sim` gives for the short run: a lockstep `rig up` on any transport equals it
    bit for bit (tests/test_up.py holds that on the loopback bus, sample by sample)."""
    from rig.config import load
    from rig.offline.simulate import controllers, simulate
    from tests.rig_helpers import mirrored

    twin = mirrored(load(PAPER, [*SHORT, *overrides]), last=2)
    result = simulate(twin, controllers(twin, ["AILC"])[0])
    return {it.iteration: (it.max_e, it.rms_e, it.max_F) for it in result.iterations}


def _start_up(spec, out, port, *extra, can=None):
    """extra: more of rig up's arguments, after the others (a flag given again wins); can: the
    --can arguments, if not the one bus on spec."""
    short = [a for o in SHORT for a in ("--set", o)]
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rig.cli",
            "up",
            "--scenario",
            str(PAPER),
            *short,
            *[x for c in (can or [spec]) for x in ("--can", c)],
            "--zenoh-port",
            str(port),
            "--rig-id",
            f"v{port}",
            "--out",
            str(out),
            "-q",
            "--watchdog-scale",
            str(SLOW),
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _numbers(proc, spec, out):
    try:
        text, _ = proc.communicate(timeout=600)
    finally:
        proc.kill()
    if proc.returncode != 0:
        logs = "".join(
            f"\n--- {n} log (tail) ---\n" + out.with_suffix(f".{n}.log").read_text()[-3000:]
            for n in ("controller", "emulator")
        )
        pytest.fail(f"rig up on {spec} exited with {proc.returncode}\n{text}{logs}")
    from rig.supervisor import report

    data = report.read(out)
    return {i: (s.max_e, s.rms_e, s.max_F) for i, s in data.summaries.items()}


def test_rig_up_on_this_transport_equals_rig_sim_as_on_loopback(tmp_path, can_spec):
    """A lockstep rig up on CAN_TRANSPORT (socketcan:vcan0 in the VM) gives rig sim's numbers
    bit for bit, as it does on the loopback bus. (Against rig sim rather than a second rig up on
    loopback: the same claim, and a rig up costs minutes under the VM's emulation.)"""
    if not os.environ.get("CAN_TRANSPORT"):
        pytest.skip("compares CAN_TRANSPORT (e.g. socketcan:vcan0, in the VM) against loopback")
    here = _numbers(
        _start_up(can_spec, tmp_path / "here.mcap", free_port()), can_spec, tmp_path / "here.mcap"
    )
    twin = _twin_numbers()
    assert sorted(here) == [0, 1, 2]
    assert here == twin  # lockstep is deterministic: bit for bit
    if can_spec.startswith("socketcan:"):  # evidence of a rig up on a kernel CAN stack, kept
        iface = can_spec.partition(":")[2]
        out = ROOT / "runs" / iface
        out.mkdir(parents=True, exist_ok=True)
        shutil.move(tmp_path / "here.mcap", out / f"rig-up-{iface}.mcap")  # tmp may be another file system
        (out / "numbers.json").write_text(json.dumps({can_spec: here, "rig sim": twin}, indent=1))


#: the paper's two joints on buses a and b, one node each: the drives' frames on both wires alike
TWO_BUSES = 'joints=[{bus="a",node=1},{bus="b",node=1}]'


def test_rig_up_on_two_buses_of_this_transport_equals_rig_sim(tmp_path, can_spec):
    """One SYNC clock over two kernel CAN interfaces (vcan0 and vcan1 in the VM): a lockstep rig
    up with a joint on each still gives rig sim's numbers bit for bit (tests/test_buses.py holds
    it sample by sample on two loopback buses)."""
    second = os.environ.get("CAN_TRANSPORT_B")
    if not os.environ.get("CAN_TRANSPORT") or not second:
        pytest.skip("needs two CAN transports, CAN_TRANSPORT and CAN_TRANSPORT_B (vcan0, vcan1 in the VM)")
    out = tmp_path / "two.mcap"
    proc = _start_up(can_spec, out, free_port(), "--set", TWO_BUSES, can=[f"a={can_spec}", f"b={second}"])
    here = _numbers(proc, f"a={can_spec}, b={second}", out)
    assert sorted(here) == [0, 1, 2]
    assert here == _twin_numbers(TWO_BUSES)  # the offline twin has no buses: the same numbers


def test_a_burst_sent_at_once_arrives_as_frames_in_order_with_receive_timestamps(pair):
    """send_all: one datagram on the loopback bus, frame by frame elsewhere; the same frames."""
    a, b = pair
    drain(b)
    burst = [
        can.Message(arbitration_id=0x181 + i, data=bytes([i] * (i % 9)), is_extended_id=False)
        for i in range(40)
    ]
    before = time.time()
    send_all(a, burst)
    got = [b.recv(1.0 * SLOW) for _ in burst]
    after = time.time()
    assert [(g.arbitration_id, bytes(g.data)) for g in got] == [
        (f.arbitration_id, bytes(f.data)) for f in burst
    ]
    assert all(before - 0.01 <= g.timestamp <= after + 0.01 for g in got)
    assert b.recv(0.05) is None


# --- CAN FD --------------------------------------------------------------------------------

_fd_buses = itertools.count()


@pytest.fixture(params=["virtual", "transport"])
def fd_pair(request, can_spec):
    """Two buses opened for CAN FD: python-can's virtual bus, and the transport under test."""
    spec = f"virtual:fd{next(_fd_buses)}" if request.param == "virtual" else can_spec
    a, b = open_bus(spec, fd=True), open_bus(spec, fd=True)
    time.sleep(0.05)
    yield a, b
    a.shutdown()
    b.shutdown()


def _fd_frames():
    """An FD frame of every FD length, with and without bit-rate switch, and classical frames
    between them."""
    rng = random.Random(21)
    frames = []
    for n in FD_LENGTHS:
        data = bytes(rng.randrange(256) for _ in range(n))
        frames.append(
            can.Message(
                arbitration_id=rng.randrange(0x800),
                data=data,
                is_extended_id=False,
                is_fd=True,
                bitrate_switch=n % 2 == 0,
            )
        )
        if n <= 8:
            frames.append(can.Message(arbitration_id=0x700 + n, data=data, is_extended_id=False))
    return frames


def _seen(msg):
    return (msg.arbitration_id, bytes(msg.data), msg.dlc, msg.is_fd, msg.bitrate_switch, msg.is_extended_id)


def test_fd_frames_arrive_with_their_flags_and_data_and_classical_ones_stay_classical(fd_pair):
    a, b = fd_pair
    drain(b)
    sent = _fd_frames()
    for msg in sent:
        a.send(msg)
    got = [b.recv(2.0) for _ in sent]
    assert None not in got, "frame lost"
    assert [_seen(g) for g in got] == [_seen(m) for m in sent]
    assert sum(g.is_fd for g in got) == len(FD_LENGTHS) and sum(not g.is_fd for g in got) == 9


def test_a_burst_of_fd_and_classical_frames_sent_at_once_arrives_in_order(fd_pair):
    a, b = fd_pair
    drain(b)
    sent = _fd_frames()
    send_all(a, sent)  # one datagram of mixed sizes on the loopback bus
    got = [b.recv(2.0) for _ in sent]
    assert None not in got, "frame lost"
    assert [_seen(g) for g in got] == [_seen(m) for m in sent]
    assert b.recv(0.05) is None


def test_an_fd_frame_of_a_length_between_fd_lengths_is_padded_as_socketcan_pads_it(fd_pair):
    a, b = fd_pair
    drain(b)
    a.send(can.Message(arbitration_id=0x181, data=bytes(range(1, 10)), is_extended_id=False, is_fd=True))
    got = b.recv(2.0)
    assert got is not None and got.is_fd
    if a.channel_info.startswith("Virtual"):  # python-can's virtual bus hands the message on as is
        assert bytes(got.data) == bytes(range(1, 10))
    else:  # the wire carries 12 bytes (DLC 9), as SocketCAN's canfd_frame does
        assert bytes(got.data) == bytes(range(1, 10)) + bytes(3)


def test_a_bus_opened_for_classical_can_neither_sends_nor_receives_fd_frames(can_spec):
    """As a SocketCAN socket without CAN_RAW_FD_FRAMES: what an FD bus sends it, it receives only
    as far as the frames are classical; an FD frame of its own is refused."""
    fd, classical = open_bus(can_spec, fd=True), open_bus(can_spec)
    try:
        time.sleep(0.05)
        fd.send(can.Message(arbitration_id=0x181, data=b"\x01" * 8, is_extended_id=False, is_fd=True))
        fd.send(can.Message(arbitration_id=0x182, data=b"\x02" * 8, is_extended_id=False))
        got = classical.recv(2.0)
        assert got is not None and (got.arbitration_id, got.is_fd) == (0x182, False)
        assert classical.recv(0.1) is None
        with pytest.raises(can.CanOperationError):
            classical.send(can.Message(arbitration_id=0x183, data=b"", is_extended_id=False, is_fd=True))
        assert fd.recv(0.1) is None
    finally:
        fd.shutdown()
        classical.shutdown()


def test_the_loopback_wire_keeps_classical_frames_as_before_and_drops_malformed_fd_ones():
    # a classical frame is SocketCAN's struct can_frame behind "rigC", as before FD: rigs of
    # either version on one machine read each other's classical frames
    old = struct.pack("=4sIB3x8s", b"rigC", 0x181, 3, b"\x01\x02\x03".ljust(8, b"\0"))
    msg = can.Message(arbitration_id=0x181, data=b"\x01\x02\x03", is_extended_id=False)
    assert encode_wire(msg) == old
    back = decode_wire(old)
    assert back is not None and _seen(back) == _seen(msg)
    fd = encode_wire(can.Message(arbitration_id=0x181, data=b"\x07" * 8, is_fd=True, bitrate_switch=True))
    assert len(fd) == 76 and fd[:4] == b"rigF"
    got = decode_wire(fd)
    assert got is not None and (got.is_fd, got.bitrate_switch, bytes(got.data)) == (True, True, b"\x07" * 8)
    no_fdf = fd[:9] + bytes([fd[9] & ~0x04]) + fd[10:]
    bad_length = fd[:8] + bytes([9]) + fd[9:]
    remote = fd[:4] + struct.pack("=I", 0x181 | 0x40000000) + fd[8:]
    for bad in (no_fdf, bad_length, remote, fd[:-1], fd + b"\0"):
        assert decode_wire(bad) is None
    assert split_datagram(old + fd + old) == [old, fd, old]
    assert split_datagram(old + fd[:-1]) is None
    with pytest.raises(ValueError, match="at most 64"):
        encode_wire(can.Message(arbitration_id=1, data=bytes(65), is_fd=True, check=False))


def test_fd_asked_of_a_transport_without_it_is_refused_before_any_frame():
    with pytest.raises(FdUnsupportedError, match="classical CAN only.*python-can opened it as CAN_20"):
        open_bus("python-can:virtual:classical-only", fd=True)  # the interface reports CAN 2.0
    # a kernel interface at the classical MTU, as `ip link add vcan0 type vcan mtu 16` makes it
    why = socketcan_fd_refusal("vcan0", 16)
    assert why is not None and "vcan0 has MTU 16" in why and "ip link set vcan0 mtu 72" in why
    assert socketcan_fd_refusal("can0", 72) is None and socketcan_fd_refusal("can0", None) is None
    assert "ip link" not in (socketcan_fd_refusal("can0", 16) or "ip link")


@pytest.mark.parametrize("command", ["up", "controller", "emulator", "probe"])
def test_fd_asked_of_a_transport_without_it_stops_the_command_in_one_line(command):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig.cli",
            command,
            "--can",
            "python-can:virtual:classical-only",
            "--set",
            "bus.fd_data_rate=2000000",
            *(["--no-zenoh"] if command in ("controller", "emulator") else []),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert r.returncode == 1, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "--can python-can:virtual:classical-only: the transport carries classical CAN only" in lines[0]
    assert "use a transport with CAN FD" in lines[0] and "no [bus] fd_data_rate" in lines[0]
    assert "rig up: CAN" not in r.stdout  # nothing was started


def test_rig_up_on_can_fd_sends_fd_frames_only_and_gives_the_numbers_of_classical_can(tmp_path, can_spec):
    """The three processes on CAN FD, on the transport under test: every frame a bus opened for
    FD hears is an FD frame with bit-rate switch, and the run's numbers are rig sim's, as
    classical CAN's are (against rig sim, not a second rig up: minutes under the VM)."""
    import threading

    port = free_port()
    # lockstep's numbers do not depend on the wall-time watchdogs: wide ones, so that a loaded
    # machine (a heartbeat late by a second) cannot stop a trial that is otherwise exact
    wide = ("--watchdog-scale", str(max(SLOW, 20.0)))
    heard: list[can.Message] = []
    sniffer, stop = open_bus(can_spec, fd=True), threading.Event()

    def listen():
        while not stop.is_set():
            if (msg := sniffer.recv(0.05)) is not None:
                heard.append(msg)

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    try:
        fd_out = tmp_path / "fd.mcap"
        fd = _numbers(
            _start_up(can_spec, fd_out, port, "--set", "bus.fd_data_rate=2000000", *wide), can_spec, fd_out
        )
    finally:
        stop.set()
        thread.join(5)
        sniffer.shutdown()
    assert sorted(fd) == [0, 1, 2]
    assert fd == _twin_numbers("bus.fd_data_rate=2000000")  # lockstep is deterministic: bit for bit
    assert len(heard) > 3 * 300 * 7  # three trials of 300 cycles, 7 frames each
    assert all(m.is_fd and m.bitrate_switch for m in heard), [m for m in heard if not m.is_fd][:3]


def test_the_loopback_bus_has_the_kernel_drop_its_own_datagrams():
    """Multicast loopback hands a sender's datagram to its own receiving socket as well; the
    loopback bus's socket filter drops it in the kernel, so a send never wakes its own process
    (nothing waits in the socket), while another bus, and the same bus opened with
    receive_own_messages, still get it."""
    from tests.procs import loopback_spec

    spec = loopback_spec()
    a, b, own = open_bus(spec), open_bus(spec), open_bus(spec, receive_own_messages=True)
    try:
        time.sleep(0.05)
        a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        assert b.recv(2.0).arbitration_id == 0x123
        with pytest.raises(BlockingIOError):  # a's own frame never reached its socket
            a._rx.recvmsg(128)
        own.send(can.Message(arbitration_id=0x124, data=b"\x02", is_extended_id=False))
        assert b.recv(2.0).arbitration_id == 0x124
        assert a.recv(2.0).arbitration_id == 0x124  # another socket's frame still arrives
        assert [m.arbitration_id for m in iter(lambda: own.recv(0.5), None)] == [0x123, 0x124]
    finally:
        for bus in (a, b, own):
            bus.shutdown()


# --- the frame path: rig.drive.frame.Frame in and out, without python-can's messages -----------
# (frame_sender and frame_source: straight on the loopback bus's wire, through can.Message on any
# other bus; the same back-to-back claims as above, on the transport under test and the virtual bus)

_frame_buses = itertools.count()


@pytest.fixture(params=["transport", "virtual"])
def any_pair(request, can_spec):
    """Two buses of the transport under test, or of python-can's virtual bus."""
    spec = can_spec if request.param == "transport" else f"virtual:frames{next(_frame_buses)}"
    a, b = open_bus(spec), open_bus(spec)
    time.sleep(0.05)
    yield a, b
    a.shutdown()
    b.shutdown()


def _random_frames(seed, n):
    rng = random.Random(seed)
    return [
        Frame(rng.randrange(0x800), bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
        for _ in range(n)
    ]


def test_frames_sent_and_received_as_frames_arrive_intact_and_in_order(any_pair):
    a, b = any_pair
    drain(b)
    send, source = frame_sender(a), frame_source(b)
    sent = _random_frames(3, 40)
    for f in sent[:9]:
        send([f])  # one by one
    send(sent[9:])  # and a burst at once
    got = [source.recv_frame(2.0) for _ in sent]
    assert got == sent
    assert all(type(g.data) is bytes for g in got)
    stamp = source.received_at()
    assert stamp is not None and abs(stamp - time.time()) < 60
    assert source.recv_frame(0.05) is None


def test_the_frame_path_and_the_message_path_read_each_other(any_pair):
    a, b = any_pair
    drain(b)
    sent = _random_frames(4, 12)
    frame_sender(a)(sent[:6])
    send_all(a, [to_message(f) for f in sent[6:]])
    source = frame_source(b)
    got = [source.recv_frame(2.0) if i % 2 else to_frame(b.recv(2.0)) for i in range(len(sent))]
    assert got == sent


def test_frames_the_protocol_code_does_not_take_are_passed_over_counted(any_pair):
    """Remote, extended and error frames never come out of recv_frame (to_frame's None); the
    data frame behind them does, within the same wait. SocketCAN hands error frames only to a
    socket that asks for them (CAN_RAW_ERR_FILTER), which the rig's do not: there the error
    frame is not received at all."""
    from can.interfaces.socketcan import SocketcanBus

    a, b = any_pair
    drain(b)
    source = frame_source(b)
    others = [
        can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=True),
    ]
    if not isinstance(b, SocketcanBus):
        others.append(can.Message(arbitration_id=0x0, is_error_frame=True, is_extended_id=False))
    for msg in others:
        a.send(msg)
    frame_sender(a)([Frame(0x182, b"\x02")])
    assert source.recv_frame(2.0) == Frame(0x182, b"\x02")
    assert source.other_frames == len(others)
    assert source.recv_frame(0.05) is None


def test_fd_frames_sent_as_frames_arrive_with_the_bus_format(fd_pair):
    a, b = fd_pair
    drain(b)
    sent = [Frame(0x181 + i, bytes(range(i))) for i in range(9)]
    frame_sender(a, FrameFormat(fd=True, brs=True))(sent)
    frame_sender(a, CLASSICAL)([Frame(0x700, b"\x05")])
    got = [b.recv(2.0) for _ in range(len(sent) + 1)]
    assert None not in got
    assert [(g.arbitration_id, bytes(g.data)) for g in got] == [(f.can_id, f.data) for f in sent] + [
        (0x700, b"\x05")
    ]
    assert all(g.is_fd and g.bitrate_switch for g in got[:-1]) and not got[-1].is_fd
    # received as frames, an FD frame's data is its wire's (padded to an FD length, as SocketCAN's)
    frame_sender(a, FrameFormat(fd=True))([Frame(0x181, bytes(range(1, 10)))])
    f = frame_source(b).recv_frame(2.0)
    assert f is not None and f.can_id == 0x181 and f.data[:9] == bytes(range(1, 10))


def test_a_frame_the_wire_cannot_carry_is_refused_on_the_frame_path_as_on_the_message_path(can_spec):
    a = open_bus(can_spec)
    try:
        for send in (frame_sender(a), lambda fs: send_all(a, [to_message(f) for f in fs])):
            with pytest.raises(can.CanError):
                send([Frame(0x181, bytes(9))])
        with pytest.raises(can.CanError):  # FD on a bus opened for classical CAN
            frame_sender(a, FrameFormat(fd=True))([Frame(0x181, b"\x01")])
    finally:
        a.shutdown()


# --- the loopback wire, read without can.Message: the same frames as through it ----------------

_wire_frames = st.builds(
    lambda cid, flags, n, fd, brs, dlc, data: (cid | flags, fd, brs, dlc, data[:n]),
    st.integers(0, 0x1FFFFFFF),
    st.sampled_from([0, CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG, CAN_EFF_FLAG | CAN_RTR_FLAG]),
    st.integers(0, 64),
    st.booleans(),
    st.booleans(),
    st.integers(0, 255),
    st.binary(min_size=64, max_size=64),
)


def _wire(cid, fd, brs, dlc, data):
    """A frame's bytes as the wire has them, any header the struct can hold (malformed ones too)."""
    if fd:
        flags = CANFD_FDF | (CANFD_BRS if brs else 0) if dlc % 3 else dlc & 0x7
        return struct.pack("=4sIBB2x64s", b"rigF", cid, FD_LENGTHS[dlc % 16] if dlc % 5 else dlc, flags, data)
    return struct.pack("=4sIB3x8s", b"rigC", cid, dlc % 12, data[:8])


_datagrams = st.one_of(
    st.lists(_wire_frames, max_size=6).map(lambda fs: b"".join(_wire(*f) for f in fs)),
    st.lists(_wire_frames, min_size=1, max_size=6).flatmap(
        lambda fs: st.integers(0, len(b"".join(_wire(*f) for f in fs))).map(
            lambda cut: b"".join(_wire(*f) for f in fs)[:cut]  # cut anywhere
        )
    ),
    st.binary(max_size=200),
    st.lists(st.sampled_from([b"rigC", b"rigF", b"\x00" * 16, b"rig"]), max_size=8).map(b"".join),
)


def _seen_all(msg):
    return (
        msg.arbitration_id,
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_error_frame,
        msg.is_fd,
        msg.bitrate_switch,
        msg.error_state_indicator,
        msg.dlc,
        bytes(msg.data),
    )


@settings(max_examples=400, deadline=None)
@given(_datagrams)
def test_a_datagram_read_as_frames_is_what_it_is_read_as_messages(datagram):
    """unpack_datagram (the bus's reading, classical bursts in one pass) against the reading it
    replaces: split_datagram, then decode_wire frame by frame; and Frames (wire_frame) against
    to_frame of those messages. Any bytes at all: a malformed datagram or frame is no frame."""
    through_messages = [m for part in split_datagram(datagram) or () if (m := decode_wire(part, "c", 1.0))]
    read = unpack_datagram(datagram)
    assert [_seen_all(wire_message(f, "c", 1.0)) for f in read] == [_seen_all(m) for m in through_messages]
    assert [wire_frame(f) for f in read] == [to_frame(m) for m in through_messages]


_base_datagrams = st.lists(
    st.tuples(st.integers(0, 0x7FF), st.integers(0, 8), st.binary(min_size=8, max_size=8)), max_size=6
).map(lambda fs: b"".join(struct.pack("=4sIB3x8s", b"rigC", cid, n, data) for cid, n, data in fs))


@settings(max_examples=400, deadline=None)
@given(st.one_of(_datagrams, _base_datagrams))
def test_a_datagram_of_base_frames_is_read_in_one_pass_as_frame_by_frame(datagram):
    """base_frames (the bus's reading of the rig's own bursts) against unpack_datagram, then
    wire_frame frame by frame: the same Frames, or None and unpack_datagram reads it. Any bytes."""
    read = unpack_datagram(datagram)
    base = base_frames(datagram)
    # classical frames (no FD flags) of 11-bit identifiers with no flag bits, none left out
    all_base = len(datagram) == len(read) * 20 and all(f[0] <= 0x7FF and not f[2] for f in read)
    assert (base is not None) == all_base, (datagram, read)
    if base is not None:
        assert base == [wire_frame(f) for f in read]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=12)), max_size=6))
def test_a_burst_is_put_on_the_wire_as_its_frames_are_one_by_one(frames):
    frames = [Frame(can_id, data) for can_id, data in frames]
    if any(len(f.data) > 8 for f in frames):
        with pytest.raises(ValueError, match="at most 8 data bytes"):
            classical_datagram(frames)
        return
    assert classical_datagram(frames) == b"".join(encode_frame(f) for f in frames)


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, 0x7FF),
    st.binary(max_size=70),
    st.sampled_from([CLASSICAL, FrameFormat(fd=True), FrameFormat(fd=True, brs=True), FrameFormat(brs=True)]),
)
def test_a_frame_is_put_on_the_wire_as_its_message_is(can_id, data, fmt):
    f = Frame(can_id, data)
    try:
        expected = encode_wire(to_message(f, fmt))
    except ValueError as exc:
        with pytest.raises(ValueError, match=str(exc)):
            encode_frame(f, fmt)
        return
    assert encode_frame(f, fmt) == expected


def test_malformed_datagrams_on_the_loopback_bus_are_no_frames_and_break_nothing():
    """Whatever a sender on the group puts in a datagram: recv and recv_frame take only the
    rig's well-formed frames (those of a datagram that is a whole number of them), in order."""
    from tests.procs import loopback_spec

    spec = loopback_spec()
    group, port = spec.removeprefix("loopback:").rsplit(":", 1)
    rx, tx = open_bus(spec), open_bus(spec)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    good = encode_frame(Frame(0x181, b"\x01\x02"))
    fd = encode_frame(Frame(0x182, b"\x03"), FrameFormat(fd=True))  # a classical bus drops it
    hostile = [
        b"",
        b"rigC",
        good[:-1],
        good + b"\x00",
        good + good[:7],
        good[:8] + bytes([9]) + good[9:],  # dlc 9 on a classical frame: that frame only is dropped
        b"rigF" + bytes(72),
        fd,
        bytes(range(256)) * 4,
        b"\xff" * 4000,  # longer than the receive buffer
        good[:4] + struct.pack("=I", 0x181 | CAN_RTR_FLAG) + good[8:],  # remote: recv's, not recv_frame's
    ]
    try:
        time.sleep(0.05)
        for bad in hostile:
            raw.sendto(bad, (group, int(port)))
        raw.sendto(good[:8] + bytes([9]) + good[9:] + good, (group, int(port)))
        tx.send(can.Message(arbitration_id=0x183, data=b"\x04", is_extended_id=False))
        source = frame_source(rx)
        got = []
        while (f := source.recv_frame(0.5)) is not None:
            got.append(f)
        assert got == [Frame(0x181, b"\x01\x02"), Frame(0x183, b"\x04")]
        assert source.other_frames == 1  # the remote frame
        for bad in hostile:
            raw.sendto(bad, (group, int(port)))
        tx.send(can.Message(arbitration_id=0x184, data=b"", is_extended_id=False))
        seen = []
        while (msg := rx.recv(0.5)) is not None:
            seen.append((msg.arbitration_id, msg.is_remote_frame))
        assert seen == [(0x181, True), (0x184, False)]
    finally:
        raw.close()
        rx.shutdown()
        tx.shutdown()


class _NoSystemCalls:
    """A socket stand-in: any use of it fails the test."""

    def __getattr__(self, name):
        raise AssertionError(f"the socket was used ({name}) for a frame already in hand")


def test_frames_then_a_sync_go_in_order_and_the_rest_of_a_datagram_comes_without_a_system_call(any_pair):
    """Master.send_all_then_sync (a lockstep cycle's RPDOs with the next SYNC): what send_all and
    send_sync send, in that order; the bus set hands out the rest of what it read with the first
    frame without touching the socket (the loopback bus: one datagram), and a bus that holds
    nothing for its caller (python-can's) says so, its frames coming by recv_frame."""
    from rig.drive.busset import BusSet
    from rig.drive.master import Master
    from rig.drive.sync import encode

    a, b = any_pair
    drain(b)
    master, buses = Master(a), BusSet([b])
    rpdos = [Frame(0x201, b"\x0f\x00\x10\x00"), Frame(0x202, b"\x0f\x00\xf0\xff")]
    assert master.send_all_then_sync(rpdos) == 1
    first = buses.recv_frame(2.0)
    loopback = isinstance(b, LoopbackBus)
    if loopback:
        rx, b._rx = b._rx, _NoSystemCalls()
    try:
        rest = []
        while (f := buses.next_in_hand()) is not None:
            rest.append(f)
    finally:
        if loopback:
            b._rx = rx
    if not loopback:
        assert rest == []
        rest = [buses.recv_frame(2.0) for _ in range(2)]
    assert [first, *rest] == [*rpdos, encode(1)]
    assert buses.next_in_hand() is None
    master.send_all_then_sync([])
    assert buses.recv_frame(2.0) == encode(2)


def test_a_masters_rpdo1s_and_sync_arrive_as_their_frames_on_every_bus(any_pair):
    """Master.send_rpdo1s: each node's RPDO1, then the next SYNC when asked, arrive as the frames
    of encode_rpdo1 and sync.encode (on the loopback bus packed straight into the datagram)."""
    from rig.drive.master import Master
    from rig.drive.pdo import encode_rpdo1
    from rig.drive.sync import encode

    a, b = any_pair
    drain(b)
    master = Master(a)
    master.send_rpdo1s((1, 2), (0x0F, 0x07), (16, -16), True)
    master.send_rpdo1s((2,), (0x06,), (-32768,), False)
    got = [b.recv_frame(2.0) if isinstance(b, LoopbackBus) else to_frame(b.recv(2.0)) for _ in range(4)]
    assert got == [
        encode_rpdo1(1, 0x0F, 16),
        encode_rpdo1(2, 0x07, -16),
        encode(1),
        encode_rpdo1(2, 0x06, -32768),
    ]
    assert master.sync_counter == 1


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.integers(1, 127), min_size=1, max_size=40, unique=True).flatmap(
        lambda nodes: st.tuples(
            st.just(nodes),
            st.lists(st.integers(0, 0xFFFF), min_size=len(nodes), max_size=len(nodes)),
            st.lists(st.integers(-0x8000, 0x7FFF), min_size=len(nodes), max_size=len(nodes)),
        )
    ),
    st.booleans(),
    st.integers(0, 240),
)
def test_a_masters_rpdo1s_packed_on_the_wire_are_the_datagrams_of_their_frames(rpdo1s, then_sync, counter):
    """The loopback wire's datagram Master.send_rpdo1s packs itself, byte for byte the datagrams
    send_all and send_all_then_sync make of encode_rpdo1's frames (beyond MAX_BATCH frames it
    sends those)."""
    from rig.drive.master import Master

    nodes, cws, torques = rpdo1s
    bus = LoopbackBus(f"239.74.73.71:{free_port(udp=True)}")
    try:
        sent: list[bytes] = []
        bus._sendto = sent.append
        packed, as_frames = Master(bus), Master(bus)
        as_frames._send_wire = None
        packed.sync_counter = as_frames.sync_counter = counter
        packed.send_rpdo1s(nodes, cws, torques, then_sync)
        n = len(sent)
        as_frames.send_rpdo1s(nodes, cws, torques, then_sync)
        assert n >= 1 and sent[:n] == sent[n:]
        assert packed.sync_counter == as_frames.sync_counter
    finally:
        bus.shutdown()


def test_no_frames_put_no_datagram_on_the_wire():
    bus = LoopbackBus(f"239.74.73.71:{free_port(udp=True)}")
    try:
        sent: list[bytes] = []
        bus._sendto = sent.append
        bus.send_frames([])
        bus.send_frames([Frame(0x80, b"")])
        assert sent == [encode_frame(Frame(0x80, b""))]
    finally:
        bus.shutdown()
