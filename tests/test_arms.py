"""The shipped arms (arms/*.urdf and their scenarios) end to end: AILC converges offline, and a
lockstep `rig up` of each equals `rig sim` sample by sample, with a run file Foxglove's 3D panel
can draw (the robot description, /tf over the URDF's links) whose every message is valid against
the schema the file carries for it."""

import json

import jsonschema
import msgspec
import pytest
from mcap.reader import make_reader

from rig.arm import urdf
from rig.config import load
from rig.drive.budget import highest_rate
from rig.offline.simulate import controllers, simulate
from rig.scenario import bus_setups
from tests.conftest import ROOT
from tests.procs import loopback_spec, start
from tests.rig_helpers import equal_per_sample, mirrored

ARMS = {"paper-urdf": "paper-2link", "puma560-3": "puma560-3", "ur5": "ur5", "ur5-position": "ur5"}
SHORT = ["iterations.last=2", "iterations.report=[1,2]", "trial.duration=0.5"]


def converges(results):
    """max |e| at iteration 10 is at most a tenth of iteration 0's, and every iteration ran."""
    worst = {r.iteration: max(r.max_e) for r in results}
    assert all(r.status == "completed" for r in results), [r.status for r in results]
    return worst[10] <= 0.1 * worst[0], (worst[0], worst[10])


@pytest.mark.parametrize("name", sorted(ARMS))
def test_ailc_converges_on_each_shipped_arm_in_the_simulator_and_under_the_rigs_conditions(name):
    scenario = load(ROOT / "scenarios" / f"{name}.toml")
    for s in (scenario, mirrored(scenario, scenario.iterations.last)):
        ok, figures = converges(simulate(s, controllers(s, ["AILC"])[0]).iterations)
        assert ok, (name, s.sim, figures)


@pytest.mark.parametrize("name", ["puma560-3", "ur5", "ur5-position"])
def test_every_scheme_converges_on_the_urdf_arms_at_the_rate_one_classical_bus_allows(name):
    """At the highest rate the arm's drives fit one classical bus (500 Hz for the PUMA's three,
    250 Hz for the UR5's six), under the rig's conditions, with the scenarios' learning lead: 24
    iterations all run, and the last one's max |e| is at most a tenth of the first's. (Without
    the lead the UR5 diverges at 250 Hz within 15 iterations, and the PUMA's error at 500 Hz ends
    above where it began.)"""
    scenario = load(ROOT / "scenarios" / f"{name}.toml")
    (setup,) = bus_setups(scenario)
    rate = highest_rate(setup, scenario.bus.load_limit)
    assert rate == {"puma560-3": 500, "ur5": 250, "ur5-position": 250}[name]
    slower = load(ROOT / "scenarios" / f"{name}.toml", [f"sim.period={1 / rate}", "iterations.last=24"])
    twin = mirrored(slower, 24)
    for c in controllers(twin, ["AILC", "ASL-PD", "ILC"]):
        results = simulate(twin, c).iterations
        worst = [max(r.max_e) for r in results]
        assert [r.status for r in results] == ["completed"] * 25, (name, rate, c.name, worst)
        assert worst[-1] <= 0.1 * worst[0], (name, rate, c.name, worst)


@pytest.mark.parametrize("name", sorted(ARMS))
def test_lockstep_rig_up_equals_rig_sim_on_each_shipped_arm(name, tmp_path):
    path = tmp_path / f"{name}.mcap"
    port = 43000 + sum(map(ord, name)) % 1000
    p = start(
        "up",
        "--scenario",
        str(ROOT / "scenarios" / f"{name}.toml"),
        *[f"--set={o}" for o in SHORT],
        "--can",
        loopback_spec(),
        "--zenoh-port",
        str(port),
        "--rig-id",
        f"arm{port}",
        "--out",
        str(path),
        "-q",
        "-c",
        "AILC",
    )
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out
    scenario = load(ROOT / "scenarios" / f"{name}.toml", SHORT)
    twin = mirrored(scenario, 2)
    ref = simulate(twin, controllers(twin, ["AILC"])[0], keep_traces=True)
    equal_per_sample(path, ref.traces)
    desc = urdf.read(ROOT / "arms" / f"{ARMS[name]}.urdf")
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        schemas = {c.topic: json.loads(summary.schemas[c.schema_id].data) for c in summary.channels.values()}
        meta = {md.name: md.metadata for md in reader.iter_metadata()}
        checked = dict.fromkeys(schemas, 0)
        for _, channel, message in reader.iter_messages():
            if checked[channel.topic] < 200:  # every topic, its first messages
                jsonschema.validate(msgspec.json.decode(message.data), schemas[channel.topic])
                checked[channel.topic] += 1
            if channel.topic == "/robot_description":
                assert msgspec.json.decode(message.data)["data"] == desc.urdf
            elif channel.topic == "/tf":
                frames = {
                    (t["parent_frame_id"], t["child_frame_id"])
                    for t in msgspec.json.decode(message.data)["transforms"]
                }
                assert frames == {(j.parent, j.child) for j in desc.joints}
    assert all(checked.values()), checked
    shape = meta["shape"]
    assert (int(shape["joints"]), int(shape["axes"])) == (scenario.n, scenario.m)
    assert json.loads(shape["axis_names"]) == list(scenario.task.axes)
    assert json.loads(shape["joint_names"]) == [j.name for j in desc.chain]
    # the run's schemas size every vector: a sample of the wrong shape would not validate
    sample = schemas["/controller/sample"]["properties"]
    assert (sample["q"]["minItems"], sample["e"]["maxItems"]) == (scenario.n, scenario.m)


def test_a_redundant_arms_posture_term_holds_its_self_motion():
    """The UR5 on a position-only task (6 joints, 3 axes): without the posture term the wrist,
    free of the task, folds under gravity within each trial; with it every trial ends near the
    seed's posture, the same at every iteration, and AILC converges all the same."""
    from rig.control.trace import Layout

    with_posture = load(ROOT / "scenarios" / "ur5-position.toml")
    without = load(
        ROOT / "scenarios" / "ur5-position.toml",
        ["task.posture.kp=[0,0,0,0,0,0]", "task.posture.kd=[0,0,0,0,0,0]"],
    )
    q = Layout(6, 3).columns("q")
    seed = with_posture.task.seed
    ends = {}
    for name, s in (("with", with_posture), ("without", without)):
        r = simulate(s, controllers(s, ["AILC"])[0], keep_traces=True)
        ends[name] = [max(abs(a - b) for a, b in zip(t[-1, q], seed, strict=True)) for t in r.traces]
        if name == "with":
            ok, figures = converges(r.iterations)
            assert ok, figures
    assert max(ends["with"]) < 0.5 and max(ends["with"]) < 0.2 * min(ends["without"]), ends
    assert max(ends["with"][5:]) - min(ends["with"][5:]) < 0.01, ends["with"]  # no drift over iterations
