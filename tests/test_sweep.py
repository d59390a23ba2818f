"""rig sweep without Dask: studies and their points, bad input, rows, the journal and resuming."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rig.cli import main
from rig.config import load
from rig.errors import ScenarioError
from rig.offline.simulate import controllers, simulate
from rig.sweep import rows, runner, table
from rig.sweep.study import StudyArgs, build, check_points, chunks, parse_vary
from rig.sweep.work import run_chunk, simulate_points

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def study(*vary: str, controllers: tuple[str, ...] = ("AILC",), fixed: tuple[str, ...] = (), **kw):
    return build(
        StudyArgs(scenario=PAPER, controllers=list(controllers), fixed=list(fixed), vary=list(vary), **kw),
        PAPER,
    )


def test_points_are_the_product_of_the_dimensions_last_fastest():
    s = study("payload.mass=0:4:3", "controllers.AILC.alpha=0.5,1")
    assert s.n_points == 6
    assert [s.values(p) for p in range(6)] == [
        (0.0, 0.5),
        (0.0, 1),
        (2.0, 0.5),
        (2.0, 1),
        (4.0, 0.5),
        (4.0, 1),
    ]
    assert s.assignments(3) == ["payload.mass=2.0", "controllers.AILC.alpha=1"]


def test_grids_log_grids_and_seeded_random_ranges():
    s = study("payload.mass=0.1:10:3:log", "disturbance.frequency=random:1:5:4")
    assert s.dims[0].values == pytest.approx((0.1, 1.0, 10.0))
    r = s.dims[1].values
    assert len(r) == 4 and all(1 <= v < 5 for v in r) and len(set(r)) == 4
    assert study("payload.mass=0.1:10:3:log", "disturbance.frequency=random:1:5:4").dims[1].values == r
    assert (
        study("payload.mass=0.1:10:3:log", "disturbance.frequency=random:1:5:4", seed=7).dims[1].values != r
    )
    # two random dimensions with one seed draw different values
    two = study("payload.mass=random:1:5:4", "disturbance.frequency=random:1:5:4")
    assert two.dims[0].values != two.dims[1].values


def test_a_scalar_sets_every_entry_of_a_vector_field_and_fields_can_vary_together(paper):
    s = study("gains.kp0+gains.kd0=20,40")
    n = len(paper.gains.kp0)
    assert s.vector_lengths == {"gains.kp0": n, "gains.kd0": n}
    entries = ", ".join(["40"] * n)
    assert s.assignments(1) == [f"gains.kp0=[{entries}]", f"gains.kd0=[{entries}]"]
    assert load(PAPER, s.assignments(1)).gains.kp0 == (40.0,) * n


def test_an_integer_field_takes_whole_grid_values_only():
    assert study("sim.delay=0:3:4").dims[0].values == (0, 1, 2, 3)
    with pytest.raises(ScenarioError, match="whole number"):
        study("sim.delay=0:3:3")


def test_a_study_file_and_the_flags_add_up(tmp_path):
    (tmp_path / "s.toml").write_text(
        f'scenario = "{PAPER}"\ncontrollers = ["ASL-PD"]\nset = ["sim.delay=1"]\n'
        '[converged]\nmetric = "rms_e"\ntolerance = 0.01\n'
        '[[vary]]\nfield = ["gains.kp0", "gains.kd0"]\nname = "K0"\nvalues = [20, 30]\n'
    )
    s = build(
        StudyArgs(study=tmp_path / "s.toml", vary=["payload.mass=1,2"], fixed=["sim.quantise=true"]), PAPER
    )
    assert (s.name, s.controllers, s.metric, s.tolerance) == ("s", ("ASL-PD",), "rms_e", 0.01)
    assert [d.name for d in s.dims] == ["K0", "payload.mass"]
    assert s.assignments(0)[:2] == ["sim.delay=1", "sim.quantise=true"]


@pytest.mark.parametrize(
    "vary,message",
    [
        ("payload.mas=0:1:2", "unknown field `mas`"),
        ("payload.mass=0:1:0", "is empty"),
        ("payload.mass=1:1:3", "is empty"),
        ("payload.mass=random:2:1:3", "is empty"),
        ("payload.mass=[]", "empty"),
        ("payload.mass=-1:1:3", r"payload.mass=-1.0: .*>= 0"),
        ("payload.mass=0:1:2:log", "positive bounds"),
        ("arm.elbow=up,sideways", 'arm.elbow="sideways"'),
        # 2 s is not a whole number of 1.5 ms periods
        ("sim.period=0.001,0.0015", "sim.period=0.0015: .* not a whole number"),
        ("payload.mass", "not FIELD=SPEC"),
    ],
)
def test_bad_input_is_one_line_before_any_work(vary, message, tmp_path, monkeypatch, capsys):
    def no_cluster(*a, **k):
        raise AssertionError("a cluster was started")

    monkeypatch.setattr(runner, "cluster", no_cluster)
    out = tmp_path / "t.parquet"
    assert main(["sweep", "--vary", vary, "-o", str(out), "--dashboard", "none"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rig sweep: error: ")
    assert __import__("re").search(message, err), err
    assert not out.exists() and not table.journal_dir(out).exists()


def test_an_unknown_controller_and_a_large_study_stop_before_any_work(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(runner, "cluster", None)
    assert main(["sweep", "--vary", "payload.mass=0:1:2", "-c", "PID", "-o", str(tmp_path / "t")]) == 1
    assert "no controller 'PID'" in capsys.readouterr().err
    assert main(["sweep", "--vary", "payload.mass=0:4:10001", "-o", str(tmp_path / "t")]) == 1
    err = capsys.readouterr().err
    assert "30,003 runs" in err and "pass --yes" in err


def test_check_points_decodes_every_point():
    check_points(study("payload.mass=0:4:3", "sim.delay=0,1"))  # fine
    # each value is fine alone, and 1.001 s is not a whole number of 2 ms periods
    with pytest.raises(
        ScenarioError, match=r"point 3 \(sim.period=0.002, trial.duration=1.001\): .* not a whole"
    ):
        check_points(study("sim.period=0.001,0.002", "trial.duration=2.0,1.001"))


def test_parse_vary_spellings():
    assert parse_vary("a.b=1:2:3").grid == "1:2:3"
    assert parse_vary("a.b=1:2:3:log").scale == "log"
    assert parse_vary("a.b=random:0:1:5").random == "0:1:5"
    assert parse_vary("a.b=[1, 2.5]").values == [1, 2.5]
    assert parse_vary("a.b=up,down").values == ["up", "down"]
    assert parse_vary("a.b+c.d=1,2").field == ["a.b", "c.d"]


def test_chunks_never_span_a_point_already_done():
    assert list(chunks([0, 1, 2, 3, 4], 2)) == [[0, 1], [2, 3], [4]]
    assert list(chunks([0, 1, 3, 4, 5, 9], 5)) == [[0, 1], [3, 4, 5], [9]]


def test_rows_are_the_simulators_results_generic_over_axes(paper):
    s = study("payload.mass=0,2", controllers=("AILC", "ASL-PD"))
    batch = run_chunk(s.chunk([0, 1]))
    t = batch.to_pylist()
    r0 = simulate(load(PAPER, s.assignments(0)), controllers(paper, ["AILC"])[0]).iterations
    n_axes, n_joints = len(r0[0].max_e), len(r0[0].max_tau)
    names = batch.schema.names
    assert [n for n in names if n.startswith("max_e")] == [f"max_e{k + 1}" for k in range(n_axes)]
    assert [n for n in names if n.startswith("max_tau")] == [f"max_tau{k + 1}" for k in range(n_joints)]
    assert len(t) == 2 * 2 * len(r0)
    assert [(r["point"], r["controller"]) for r in t[:: len(r0)]] == [
        (0, "AILC"),
        (0, "ASL-PD"),
        (1, "AILC"),
        (1, "ASL-PD"),
    ]
    # payload 0: AILC diverges in iteration 12 (tests/test_sim.py): rows that say so, not an error
    ailc0 = t[: len(r0)]
    assert [r["status"] for r in ailc0[11:14]] == ["completed", "diverged", "not run"]
    assert ailc0[12]["diverged_at"] == r0[12].diverged_at and all(r["converged_at"] is None for r in ailc0)
    for row, r in zip(ailc0, r0, strict=True):
        assert row["max_e1"] == r.max_e[0] or (math.isnan(row["max_e1"]) and math.isnan(r.max_e[0]))


def test_converged_at_is_the_first_iteration_from_which_every_later_one_converged():
    s = study("payload.mass=2", controllers=("AILC",), tolerance=0.002)
    ((_, _, run),) = simulate_points(s.chunk([0]))
    at = rows.converged_at(s.chunk([0]), run)
    assert at is not None
    below = [max(r.max_e) < 0.002 for r in run]
    assert all(below[at:]) and not below[at - 1]


def test_the_journal_resumes_and_writes_each_point_once_in_order(tmp_path):
    s = study("payload.mass=0:4:7", controllers=("AILC",))
    out = tmp_path / "t.parquet"
    j = table.Journal(out, s)
    assert not j.open().any()
    j.append(run_chunk(s.chunk([4, 5])))
    j.append(run_chunk(s.chunk([0, 1])))
    j.close()
    # a killed writer: a second segment whose last batch is cut short
    j = table.Journal(out, s)
    assert np.flatnonzero(j.open()).tolist() == [0, 1, 4, 5]
    j.append(run_chunk(s.chunk([2, 3])))
    j.append(run_chunk(s.chunk([6])))
    j.close()
    segment = sorted(table.journal_dir(out).glob("*.arrows"))[-1]
    data = segment.read_bytes()
    segment.write_bytes(data[:-100])
    j = table.Journal(out, s)
    assert np.flatnonzero(~j.open()).tolist() == [6]
    j.append(run_chunk(s.chunk([6])))
    rows_written = j.finish("parquet")
    t = pq.read_table(out)
    n_iter = len(load(PAPER).iteration_numbers)
    assert rows_written == t.num_rows == 7 * n_iter
    assert t["point"].to_pylist() == [p for p in range(7) for _ in range(n_iter)]
    assert not table.journal_dir(out).exists()
    assert table.existing_fingerprint(out) == s.fingerprint
    # the same rows as one chunk of all points
    assert t.equals(
        pa.Table.from_batches([run_chunk(s.chunk(list(range(7))))]).replace_schema_metadata(t.schema.metadata)
    )


def test_a_journal_of_another_study_is_refused(tmp_path):
    out = tmp_path / "t.parquet"
    table.Journal(out, study("payload.mass=0,1")).open()
    with pytest.raises(ScenarioError, match="another study"):
        table.Journal(out, study("payload.mass=0,2")).open()


def test_csv_holds_the_same_rows_as_parquet(tmp_path):
    import pyarrow.csv as pcsv

    s = study("payload.mass=0,2", controllers=("AILC", "ASL-PD"))
    expected = pa.Table.from_batches([run_chunk(s.chunk([0, 1]))])
    out = tmp_path / "t.csv"
    j = table.Journal(out, s)
    j.open()
    j.append(run_chunk(s.chunk([1])))
    j.append(run_chunk(s.chunk([0])))
    j.finish("csv")
    got = pcsv.read_csv(out, convert_options=pcsv.ConvertOptions(column_types=expected.schema))
    assert got.column_names == expected.column_names
    for name in expected.column_names:
        a, b = got[name].to_pylist(), expected[name].to_pylist()
        assert all(x == y or (x != x and y != y) for x, y in zip(a, b, strict=True)), name


def test_the_printed_rate_of_a_slow_study_is_not_zero():
    from rig.cli.sweep import rate

    assert rate(18, 75.5) == "0.238 runs/s"  # was "0 runs/s"
    assert rate(100_000, 30.0) == "3,333 runs/s"
