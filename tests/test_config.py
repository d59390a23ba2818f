"""Scenario files: the presets load, and bad input gets an error naming field and value."""

import msgspec
import pytest

from rig.config import Scenario, ScenarioError, load, override
from tests.conftest import PAPER, ROOT

SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.name for p in SCENARIOS])
def test_shipped_scenarios_load(path):
    s = load(path)
    assert isinstance(s, Scenario) and s.controllers


def test_paper_preset_values(paper):
    assert paper.samples == 2001
    assert list(paper.iteration_numbers) == list(range(16))
    assert paper.initial.velocity == (1.0, 1.2)
    assert paper.controllers["AILC"].alpha == 0.75


def write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text,needles",
    [
        ("[payload]\nmass = -1.0", ["payload.mass", ">= 0", "-1.0"]),
        ("[payload]\nweight = 3.0", ["unknown field `weight`", "payload"]),
        ("[sim]\nperiod = 0.0", ["sim.period", "> 0", "0.0"]),
        ("[sim]\nperiod = 'fast'", ["sim.period", "Expected `float`", "'fast'"]),
        ("[gains.schedule]\nkind = 'geometric'\nratio = -2.0", ["gains.schedule.ratio", "-2.0"]),
        ("[gains.schedule]\nkind = 'table'", ["table", "non-empty"]),
        ("[arm]\nelbow = 'left'", ["arm.elbow", "'left'"]),
        ("[arm]\nP = [1.0, 2.0]", ["arm.P", "length 5"]),
        ("[arm]\nP = [1.66, 0.42, -0.63, 3.75, 1.25]", ["arm.P[2]", "-0.63"]),
        ("[disturbance]\nfrequency = nan", ["disturbance.frequency", "finite", "nan"]),
        ("[sim]\nperiod = 0.0007", ["whole number", "0.0007"]),
        ("[iterations]\nreport = [1, 20]", ["iterations.report", "20"]),
        ("[controllers.X]\nscheme = 'pid'", ["controllers.X.scheme", "'pid'"]),
        ("[controllers.X]\nalpha = 0.5", ["controllers.X", "scheme"]),
        (
            "[drives]\nmax_torque_permille = [1000, 40000]",
            ["drives.max_torque_permille[1]", "40000"],
        ),
        ("[sim\nperiod = 1", ["not valid TOML", "line 1"]),
    ],
)
def test_bad_scenarios_name_the_field_and_value(tmp_path, text, needles):
    with pytest.raises(ScenarioError) as exc:
        load(write(tmp_path, text))
    msg = str(exc.value)
    assert str(tmp_path / "s.toml") in msg
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"


def test_missing_file():
    with pytest.raises(ScenarioError, match="cannot read scenario"):
        load("/nonexistent/s.toml")


def test_a_shorter_run_reports_the_scenarios_iterations_it_runs():
    """`--set iterations.last=3` on the paper (report 1, 5, 10, 15) ran nothing but an error."""
    assert load(PAPER).iterations.report == (1, 5, 10, 15)
    assert load(PAPER, ["iterations.last=7"]).iterations.report == (1, 5)
    assert load(PAPER, ["iterations.last=3"]).iterations.report == (1,)
    # a report the user sets is theirs, and checked as it is
    assert load(PAPER, ["iterations.last=3", "iterations.report=[2,3]"]).iterations.report == (2, 3)
    with pytest.raises(ScenarioError, match="iterations.report lists 5, outside the iterations run"):
        load(PAPER, ["iterations.last=3", "iterations.report=[1,5]"])


def test_overrides(tmp_path):
    p = write(tmp_path, "[sim]\ndelay = 0\n")
    s = load(p, ["sim.delay=1", "arm.elbow=up", 'initial.velocity="rest"', "sim.quantise=true"])
    assert s.sim.delay == 1 and s.arm.elbow == "up" and s.initial.velocity == "rest" and s.sim.quantise
    with pytest.raises(ScenarioError, match="sim.delay"):
        load(p, ["sim.delay=-3"])
    with pytest.raises(ScenarioError, match="section.field=value"):
        override({}, "nonsense")


def test_a_list_of_records_given_for_as_many_records_is_merged_record_by_record():
    """`--set joints=[{bus="a"},...]` on the UR5 puts its joints on buses; it must not wipe what
    else each record says (armature, friction, hold gains: a different arm)."""
    ur5 = ROOT / "scenarios" / "ur5.toml"
    buses = 'joints=[{bus="a"},{bus="a"},{bus="b"},{bus="b"},{bus="c"},{bus="c"}]'
    given, plain = load(ur5, [buses]), load(ur5)
    assert [j.bus for j in given.joints] == ["a", "a", "b", "b", "c", "c"]
    assert [msgspec.structs.replace(j, bus=None) for j in given.joints] == list(plain.joints)
    # another length replaces the list: the records it gives are all there is
    one = load(ur5, ['joints=[{bus="a"}]'])
    assert one.joints[0].bus == "a" and one.joints[0].armature == 0.0 != plain.joints[0].armature


def test_a_sweeps_indexed_assignment_leaves_the_base_data_alone():
    from rig.sweep.study import apply

    raw = {"joints": [{"bus": "a"}, {"bus": "b"}]}
    assert apply(raw, ['joints[1].bus="c"'])["joints"][1]["bus"] == "c"
    assert raw == {"joints": [{"bus": "a"}, {"bus": "b"}]}
