"""Several CAN buses on one SYNC clock: the joints' buses, --can per bus, the emulator and the
controller over every bus, lockstep exact (docs/buses.md)."""

import select

import can
import pytest
from msgspec.structs import replace

from rig.config import load
from rig.drive.busset import BusSet
from rig.drive.layout import DEFAULT_BUS, BusLayout, transports
from rig.drive.transport import open_bus
from rig.errors import ScenarioError
from rig.offline.simulate import controllers, simulate
from rig.vocabulary import Timing
from tests.conftest import ROOT
from tests.procs import free_port
from tests.rig_helpers import OneProcessRig, lockstep_equals_sim, mirrored, with_joints

UR5 = ROOT / "scenarios" / "ur5.toml"


def on_buses(scenario, buses, nodes=None):
    fields = {"bus": tuple(buses)}
    if nodes is not None:
        fields["node"] = tuple(nodes)
    return with_joints(scenario, **fields)


def test_the_layout_numbers_buses_as_the_joints_first_name_them():
    lay = BusLayout.of((1, 2, 1, 2), ("b", "a", "a", None))
    assert lay.names == ("b", "a", DEFAULT_BUS)
    assert lay.joint_bus == (0, 1, 1, 2)
    assert lay.nodes_on(1) == (2, 1) and lay.joints_on(1) == (1, 2)
    assert lay.joint_buses() == ("b", "a", "a", DEFAULT_BUS)


def test_one_node_id_on_two_buses_is_legal_twice_on_one_is_not(paper):
    assert on_buses(paper, ("a", "b"), (1, 1)).bus_layout().nodes == (1, 1)
    with pytest.raises(ValueError, match="joints joint1 and joint2 have one node id 3 on bus a"):
        on_buses(paper, ("a", "a"), (3, 3)).bus_layout()
    with pytest.raises(ScenarioError, match="have one node id 1 on bus a"):
        load(ROOT / "scenarios" / "paper.toml", ['joints=[{bus="a",node=1},{bus="a",node=1}]'])


@pytest.mark.parametrize(
    "given,needle",
    [
        (["a=virtual:x"], "joint joint2 is on bus b, which no --can gives: give --can b=SPEC"),
        (["a=virtual:x", "b=virtual:y", "c=virtual:z"], "no joint is on bus c (the joints' buses: a, b)"),
        (["virtual:x"], "names no bus, and the joints are on buses a, b"),
        (["a=virtual:x", "a=virtual:y"], "bus a is given twice"),
        (["a="], "no transport given for bus a"),
    ],
)
def test_can_per_bus_refusals_are_one_line(paper, given, needle):
    lay = on_buses(paper, ("a", "b")).bus_layout()
    with pytest.raises(ValueError) as exc:
        transports(given, lay, ("joint1", "joint2"))
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_a_bare_spec_is_the_one_bus(paper):
    assert transports(["socketcan:vcan0"], paper.bus_layout()) == {DEFAULT_BUS: "socketcan:vcan0"}
    lay = on_buses(paper, ("a", "b")).bus_layout()
    assert transports(["b=virtual:y", "a=virtual:x"], lay) == {"a": "virtual:x", "b": "virtual:y"}


def test_defaults_give_each_bus_a_loopback_port_of_its_own(paper):
    from rig import shell

    lay = on_buses(paper, ("a", "b")).bus_layout()
    specs = shell.can_specs(None, lay, "rig")
    assert list(specs) == ["a", "b"] and len(set(specs.values())) == 2
    assert all(s.startswith("loopback:") for s in specs.values())
    # the one default bus keeps the rig id's port
    assert shell.can_specs(["loopback"], paper.bus_layout(), "rig") == {
        DEFAULT_BUS: shell.can_spec("loopback", "rig")
    }
    with pytest.raises(ScenarioError, match="buses a and b are given one transport"):
        shell.can_specs(["a=virtual:x", "b=virtual:x"], lay, "rig")


@pytest.mark.parametrize("timing,delay", [(Timing.CIA402, 1), (Timing.IDEAL, 0)])
def test_the_paper_on_two_buses_equals_the_simulator(paper, timing, delay):
    counters = lockstep_equals_sim(on_buses(paper, ("a", "b"), (1, 1)), 1, timing, delay)
    assert "sync_lost_on_another_bus" not in counters


def test_the_ur5_as_three_buses_of_two_drives_equals_the_simulator():
    ur5 = load(UR5)
    short = replace(ur5, trial=replace(ur5.trial, duration=0.2))
    lockstep_equals_sim(on_buses(short, ("a", "a", "b", "b", "c", "c"), (1, 2, 1, 2, 1, 2)), 1)


def test_rig_up_on_two_loopback_buses_equals_the_simulator(tmp_path):
    """The paper's joints on buses a and b, a loopback bus each, the three processes of rig up:
    every logged sample equals the offline twin's, to the bit (three trials of a quarter of the
    paper's: what two buses change is every cycle's, not the trial's length)."""
    from tests.procs import kill_left, loopback_spec, start
    from tests.rig_helpers import equal_per_sample
    from tests.test_up import _port

    sets = [
        'joints=[{bus="a",node=1},{bus="b",node=1}]',
        "iterations.last=2",
        "iterations.report=[1]",
        "trial.duration=0.5",
    ]
    scenario = load(ROOT / "scenarios" / "paper.toml", sets)
    a, b = loopback_spec(), loopback_spec()
    if a == b:
        b = a.rpartition(":")[0] + f":{int(a.rpartition(':')[2]) + 1}"
    port = _port()
    out_file = tmp_path / "two.mcap"
    args = [
        "up",
        *[x for s in sets for x in ("--set", s)],
        *["--can", f"a={a}", "--can", f"b={b}"],
        *["--zenoh-port", str(port), "--rig-id", f"buses{port}", "--out", str(out_file), "-q", "-c", "AILC"],
    ]
    p = start(*args)
    try:
        said, _ = p.communicate(timeout=300)
    finally:
        kill_left(p)
    assert p.returncode == 0, said
    assert f"CAN a={a}, b={b}" in said
    assert "bus a: joint1 (1) on classical CAN" in said and "bus b: joint2 (1) on classical CAN" in said
    twin = mirrored(scenario, 2)
    ref = simulate(twin, controllers(twin, ["AILC"])[0], keep_traces=True)
    equal_per_sample(out_file, ref.traces)


def test_rig_up_refuses_a_bus_not_given_before_anything_starts(tmp_path, capsys):
    from rig import cli

    sets = ['joints=[{bus="a"},{bus="b"}]']
    code = cli.main(
        [
            "up",
            *[x for s in sets for x in ("--set", s)],
            "--can",
            "a=virtual:x",
            "--out",
            str(tmp_path / "r.mcap"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 1 and "joint joint2 is on bus b, which no --can gives: give --can b=SPEC" in err
    assert not list(tmp_path.iterdir())  # no run's files: refused before anything started


def two_bus_paper(paper):
    return mirrored(on_buses(paper, ("a", "b"), (1, 1)), 1)


def test_a_foreign_sync_on_one_bus_stops_the_drives_naming_that_bus(paper):
    import can

    from rig import messages as m
    from rig.drive import sync
    from rig.drive.transport import open_bus

    rig = OneProcessRig(two_bus_paper(paper), tpdo_timeout=0.05, exact=False)
    # another SYNC producer on bus b (the rig's virtual channels are named <rig>-<bus>)
    channel = rig.buses[3].channel_info.rpartition(" ")[2].strip("'")
    other = open_bus(f"virtual:{channel}") if channel.endswith("-b") else None
    try:
        assert other is not None, rig.buses[3].channel_info
        frame = sync.encode(1)
        other.send(can.Message(arbitration_id=frame.can_id, data=frame.data, is_extended_id=False))
        c = rig.controller
        for _ in range(20):
            c.step_lockstep()
        assert c.core.mode.value == "stopped"
        assert c.core.abort_reason == "bus b: a SYNC it did not send (COB-ID 0x080): another SYNC producer"
        assert any(e.text == c.core.abort_reason for e in c.events)
        reply = c.command(m.Enable())
        assert reply.ok
    finally:
        if other is not None:
            other.shutdown()
        rig.close()


def test_a_drive_is_named_by_its_bus_where_node_ids_repeat(paper):
    """Node 1 on bus a and node 1 on bus b: the enabled event, an EMCY's fault and the abort
    name the drive with its bus."""
    import can

    from rig.drive.emcy import ErrorCode
    from rig.drive.transport import open_bus

    rig = OneProcessRig(two_bus_paper(paper), tpdo_timeout=0.05, exact=False)
    channel = rig.buses[3].channel_info.rpartition(" ")[2].strip("'")
    other = open_bus(f"virtual:{channel}") if channel.endswith("-b") else None
    try:
        assert other is not None, rig.buses[3].channel_info
        c = rig.controller
        enabled = [e.text for e in c.events if e.text.startswith("drives enabled:")]
        assert (
            len(enabled) == 1 and "enabled: bus a: node 1 " in enabled[0] and "; bus b: node 1 " in enabled[0]
        )
        code = ErrorCode.SYNC_SEQUENCE  # not a warning: a fault that stops the drives
        other.send(
            can.Message(
                arbitration_id=0x081, data=code.to_bytes(2, "little") + bytes(6), is_extended_id=False
            )
        )
        rig.run_iteration("AILC", 0)  # lockstep cycles only in a trial: its first cycle takes the EMCY
        assert c.core.mode.value == "stopped"
        assert c.core.abort_reason.startswith(f"bus b: node 1: EMCY 0x{code:04X}"), c.core.abort_reason
        assert c.core.emcy_counts == {(1, code): 1}  # joint 2's drive
    finally:
        if other is not None:
            other.shutdown()
        rig.close()


def test_a_drive_that_does_not_answer_bring_up_is_named_with_its_bus():
    from rig.controller.options import ControllerOptions
    from rig.controller.process import ControllerProcess
    from rig.drive.master import DriveError

    ends = {b: open_bus(f"virtual:mute-{b}") for b in ("a", "b")}
    try:
        options = ControllerOptions(nodes=(1, 1), buses=("a", "b"), listen_first=0.0, wait_for_drives=0.0)
        with pytest.raises(DriveError, match=r"^bus a: node 1: no SDO answer for 0x1000:0"):
            ControllerProcess(ends, options).configure_drives()
    finally:
        for bus in ends.values():
            bus.shutdown()


def test_another_master_on_one_bus_is_refused_before_bring_up_naming_the_bus(paper):
    import can

    from rig.controller.options import ControllerOptions
    from rig.controller.process import ControllerProcess
    from rig.drive import sync
    from rig.drive.transport import open_bus
    from rig.errors import BusError

    ends = {b: open_bus(f"virtual:listen-{b}") for b in ("a", "b")}
    other = open_bus("virtual:listen-b")
    try:
        options = ControllerOptions(nodes=(1, 1), buses=("a", "b"), listen_first=0.2, wait_for_drives=0.0)
        c = ControllerProcess(ends, options)
        frame = sync.encode(1)
        other.send(can.Message(arbitration_id=frame.can_id, data=frame.data, is_extended_id=False))
        with pytest.raises(BusError, match=r"another CANopen master is active on bus b \(.*\): SYNC"):
            c.configure_drives()
    finally:
        for bus in (*ends.values(), other):
            bus.shutdown()


def test_rig_probe_probes_each_bus(paper, capsys):
    from rig import cli
    from rig.drive.transport import open_bus
    from rig.plant_emulator.options import EmulatorOptions
    from rig.plant_emulator.process import EmulatorProcess

    scenario = on_buses(paper, ("a", "b"), (1, 1))
    ends = {b: open_bus(f"virtual:probe-{b}") for b in ("a", "b")}
    emu = EmulatorProcess(scenario, ends, EmulatorOptions(listen_first=0.0))
    th, stop = emu.start()
    try:
        sets = ["--set", 'joints=[{bus="a",node=1},{bus="b",node=1}]']
        rc = cli.main(["probe", *sets, "--can", "a=virtual:probe-a", "--can", "b=virtual:probe-b"])
    finally:
        stop.set()
        th.join(5)
        for bus in ends.values():
            bus.shutdown()
    out = capsys.readouterr().out
    assert "rig probe: bus a: nodes 1 on virtual:probe-a" in out
    assert "rig probe: bus b: nodes 1 on virtual:probe-b" in out
    assert "bus a: joint1 (1) on classical CAN" in out and "bus b: joint2 (1) on classical CAN" in out
    assert rc == 0, out


def test_each_bus_is_timed_on_its_own():
    from rig.controller.timing import TrialTiming

    t = TrialTiming(3, ("a", "b"))
    for k, (sync_a, sync_b, miss_b) in enumerate(
        [(10_000, 30_000, 0), (20_000, 50_000, 1), (40_000, 90_000, 1)]
    ):
        deadline = 1_000_000 * k
        t.record(sync_a, 5_000, 7_000, miss_b, deadline + sync_a)
        t.record_buses([deadline + sync_a, deadline + sync_b], deadline, [0, miss_b])
    a, b = t.stats("test", None, ([], 0)).buses
    assert (a.bus, a.period_error_max, a.missed_tpdo) == ("a", 40.0, 0)
    assert (b.bus, b.period_error_max, b.missed_tpdo) == ("b", 90.0, 2)
    assert b.period_error_p50 == 50.0
    assert TrialTiming(3, ("can",)).stats("test", None, ([], 0)).buses == []


def _loopback_pair():
    """Two ends of a loopback bus on a port of this test's own."""
    spec = f"loopback:239.74.73.71:{free_port(udp=True)}"
    return open_bus(spec), open_bus(spec)


def _readable(bus) -> None:
    """Until the bus's socket has a datagram (no frame is asserted on before it arrived)."""
    ready, _, _ = select.select([bus.fileno()], [], [], 5.0)
    assert ready, "the datagram never arrived"


def test_a_frame_behind_a_filtered_one_in_a_datagram_is_received_at_once():
    # the loopback bus sends a burst as one datagram; a frame its filters reject ahead of one
    # they take must not end recv(0), or select on the descriptor would wait with that frame
    # already in user space (BusSet's wait over several buses)
    (tx_a, rx_a), (tx_b, rx_b) = _loopback_pair(), _loopback_pair()
    buses = (rx_a, rx_b, tx_a, tx_b)
    try:
        for rx in (rx_a, rx_b):
            rx.set_filters([{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
        tx_a.send_many(
            [
                can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False),
                can.Message(arbitration_id=0x181, data=b"\x02", is_extended_id=False),
            ]
        )
        _readable(rx_a)
        one = BusSet([rx_a, rx_b])
        msg = one.recv(0.0)
        assert msg is not None and msg.arbitration_id == 0x181 and one.index == 0
        assert one.recv(0.0) is None
        # one bus alone: the same, through its own recv
        tx_b.send_many(
            [
                can.Message(arbitration_id=0x123, data=b"\x03", is_extended_id=False),
                can.Message(arbitration_id=0x181, data=b"\x04", is_extended_id=False),
            ]
        )
        _readable(rx_b)
        alone = BusSet([rx_b])
        assert alone.recv == rx_b.recv
        msg = alone.recv(0.0)
        assert msg is not None and bytes(msg.data) == b"\x04" and alone.index == 0
    finally:
        for bus in buses:
            bus.shutdown()


def test_select_waits_only_on_buses_that_filter_before_user_space():
    a, b = _loopback_pair()
    virtual = open_bus("virtual:busset-descriptor")
    try:
        assert BusSet([a, b]).fds == [a.fileno(), b.fileno()]
        assert BusSet([a, virtual]).fds is None  # polled in turn
    finally:
        for bus in (a, b, virtual):
            bus.shutdown()
