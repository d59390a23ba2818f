"""rig sweep on Dask: a study's rows against rig sim for every point, a worker killed mid-study,
a study stopped and resumed, and no process outliving the command."""

from __future__ import annotations

import json
import logging
import math
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pyarrow.parquet as pq
import pytest

from rig.cli import main
from rig.sweep import table
from rig.sweep.study import StudyArgs, build

#: one worker runs them all under pytest -n: the module's undisturbed run (or cluster) is made once
pytestmark = pytest.mark.xdist_group("sweep_dask")

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
#: how long a subprocess study may take on a loaded 2-core machine before the test gives up
DEADLINE = 180.0


@pytest.fixture(scope="module")
def scheduler():
    """One LocalCluster for the module's in-process studies (they reach it with --scheduler)."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        silence_logs=logging.ERROR,
    ) as cluster:
        yield cluster.scheduler_address


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


STUDY = [
    "-s",
    str(PAPER),
    "-c",
    "AILC",
    "-c",
    "ASL-PD",
    # payload 0 diverges (AILC in iteration 12); sim.delay splits a chunk into two batches
    "--vary",
    "payload.mass=0,2",
    "--vary",
    "gains.kp0+gains.kd0=30,40",
    "--vary",
    "sim.delay=0,1",
]


def test_every_points_rows_are_rig_sims_for_that_point(scheduler, tmp_path, capsys):
    out = tmp_path / "s.parquet"
    assert main(["sweep", *STUDY, "--chunk", "3", "--scheduler", scheduler, "-o", str(out), "--plot"]) == 0
    for figure in ("s-converge.png", "s-final-error.png"):
        assert (tmp_path / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = pq.read_table(out).to_pylist()
    study = build(StudyArgs(scenario=PAPER, controllers=["AILC", "ASL-PD"], vary=STUDY[7::2]), PAPER)
    assert study.n_points == 8
    capsys.readouterr()
    at = 0
    for p in range(study.n_points):
        command = shlex.split(study.sim_command(p))
        assert main([*command[1:], "--json"]) == 0
        records = json.loads(capsys.readouterr().out)
        shared = set(records[0]) & set(rows[0])
        assert {"max_e1", "rms_e1", "max_F1", "max_tau1", "status", "diverged_at"} <= shared
        for record in records:
            row = rows[at]
            at += 1
            assert row["point"] == p
            assert all(_same(row[k], record[k]) for k in shared), (
                p,
                record["controller"],
                record["iteration"],
            )
    assert at == len(rows)
    assert any(r["status"] == "diverged" for r in rows)
    # run again: the table is this study's, complete; nothing runs
    before = out.stat().st_mtime_ns
    assert main(["sweep", *STUDY, "--scheduler", "tcp://127.0.0.1:9", "-o", str(out)]) == 0
    assert "already holds this study's rows" in capsys.readouterr().out and out.stat().st_mtime_ns == before


def _children(proc: psutil.Process) -> list[psutil.Process]:
    return proc.children(recursive=True)


def _workers(proc: psutil.Process) -> list[psutil.Process]:
    out = []
    for c in _children(proc):
        try:
            if "spawn_main" in " ".join(c.cmdline()) and c.status() != psutil.STATUS_ZOMBIE:
                out.append(c)
        except psutil.NoSuchProcess:
            pass
    return out


def _left(spawned: set[int]) -> list[str]:
    """Which of the command's processes are still there 5 s after it exited (as
    tests/test_runtime.py allows the canary: a child sees its parent gone a moment later)."""
    deadline = time.monotonic() + 5
    while True:
        left = []
        for pid in spawned:
            try:
                p = psutil.Process(pid)
                if p.status() != psutil.STATUS_ZOMBIE:
                    left.append(p)
            except psutil.NoSuchProcess:
                pass
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    names = [" ".join(p.cmdline())[:120] for p in left]
    for p in left:
        p.kill()
    return names


def _wait(what: str, condition) -> None:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > DEADLINE:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.05)


def _rows_in_journal(out: Path) -> bool:
    segments = list(table.journal_dir(out).glob("*.arrows"))
    return any(s.stat().st_size > 2000 for s in segments)


LONG = ["-s", str(PAPER), "-c", "AILC", "--vary", "payload.mass=0:4:200", "--chunk", "2"]


def _sweep(out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rig.cli",
            "sweep",
            *LONG,
            "--workers",
            "2",
            "--dashboard",
            "none",
            "-o",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _complete_and_once(out: Path) -> None:
    t = pq.read_table(out, columns=["point", "controller", "iteration"])
    keys = list(zip(*(t[c].to_pylist() for c in t.column_names), strict=True))
    n_iter = len(range(0, 16))
    assert len(keys) == len(set(keys)) == 200 * n_iter
    assert {k[0] for k in keys} == set(range(200))


def test_a_worker_killed_mid_study_leaves_a_complete_duplicate_free_table(tmp_path):
    out = tmp_path / "k.parquet"
    proc = _sweep(out)
    try:
        parent = psutil.Process(proc.pid)
        _wait("the first rows", lambda: _rows_in_journal(out) or proc.poll() is not None)
        workers = _workers(parent)
        assert proc.poll() is None and len(workers) == 2, "the study ended before a worker could be killed"
        killed = workers[0].pid
        workers[0].send_signal(signal.SIGKILL)
        # the nanny starts another worker in its place, which must not outlive the command either
        _wait(
            "a new worker",
            lambda: proc.poll() is not None or {w.pid for w in _workers(parent)} - {killed, workers[1].pid},
        )
        spawned = {c.pid for c in _children(parent)}
        stdout, stderr = proc.communicate(timeout=DEADLINE)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    _complete_and_once(out)
    assert not table.journal_dir(out).exists()
    assert not _left(spawned)


def test_a_stopped_study_keeps_its_rows_and_resumes(tmp_path, scheduler):
    out = tmp_path / "r.parquet"
    proc = _sweep(out)
    try:
        parent = psutil.Process(proc.pid)
        _wait("the first rows", lambda: _rows_in_journal(out) or proc.poll() is not None)
        assert proc.poll() is None, "the study ended before it could be stopped"
        spawned = {c.pid for c in _children(parent)}
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=DEADLINE)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    assert "resumes" in stderr and "Traceback" not in stderr
    # the cluster's processes went with the command
    assert not _left(spawned)
    assert table.journal_dir(out).exists() and not out.exists()
    done = int(
        table.Journal(out, build(StudyArgs(scenario=PAPER, controllers=["AILC"], vary=[LONG[5]]), PAPER))
        .open()
        .sum()
    )
    assert 0 < done < 200
    result = subprocess.run(
        [sys.executable, "-m", "rig.cli", "sweep", *LONG, "--scheduler", scheduler, "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=DEADLINE,
    )
    assert result.returncode == 0, result.stderr
    assert f"resuming after {done:,} points done" in result.stdout
    _complete_and_once(out)
