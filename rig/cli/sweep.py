"""`rig sweep`: a study of many scenario variants on Dask, written as one Parquet (or CSV) table."""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rig.cli.common import DEFAULT_SCENARIO, checked
from rig.errors import ScenarioError

positive_int = checked(int, lambda n: n >= 1, "a whole number >= 1")
point_number = checked(int, lambda n: n >= 0, "a point number >= 0")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sweep",
        help="a study: where learning converges over many scenario variants, on Dask, as one table",
        description="Run a study (a scenario, its controllers, fields to vary, what counts as converged) "
        "on a Dask LocalCluster or an existing cluster; rows stream to one Parquet (or CSV) table, "
        "and an interrupted study resumes where it stopped. See docs/sweep.md.",
    )
    p.add_argument("study", type=Path, nargs="?", help="study TOML (or say it with the flags below)")
    what = p.add_argument_group("the study (added to, or instead of, the study file)")
    what.add_argument(
        "--scenario",
        "-s",
        type=Path,
        default=None,
        help="scenario TOML (default: the study's, else scenarios/paper.toml)",
    )
    what.add_argument(
        "--controller",
        "-c",
        action="append",
        default=[],
        metavar="NAME",
        help="run this controller of the scenario (repeatable; default: the study's, else all)",
    )
    what.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a scenario field every point gets, as with rig sim --set (repeatable)",
    )
    what.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="FIELD=SPEC",
        help="vary a field: start:stop:count[:log], random:low:high:count[:log] or a,b,c "
        "(FIELD may be A+B: several fields taking one value; repeatable, each a dimension)",
    )
    what.add_argument(
        "--metric",
        choices=["max_e", "rms_e"],
        default=None,
        help="converged: this metric below --tolerance on every axis (default max_e)",
    )
    what.add_argument(
        "--tolerance",
        type=float,
        default=None,
        metavar="M",
        help="converged: the metric below this, m (default 0.001)",
    )
    what.add_argument(
        "--seed", type=int, default=None, help="seed of random ranges (default: the study's, else 0)"
    )
    out = p.add_argument_group("the table")
    out.add_argument(
        "--out",
        "-o",
        type=Path,
        default=None,
        help="the table (default: sweeps/STUDY.parquet, or .csv with --csv)",
    )
    out.add_argument("--csv", action="store_true", help="write CSV instead of Parquet")
    out.add_argument(
        "--restart", action="store_true", help="discard earlier (or partial) rows at --out, run anew"
    )
    out.add_argument(
        "--plot",
        action="store_true",
        help="PNG figures beside the table: iterations to converge over two fields, final error against one",
    )
    out.add_argument(
        "--plot-fields",
        metavar="X[,Y]",
        default=None,
        help="the dimensions the figures use (default: the first two)",
    )
    dask = p.add_argument_group("where it runs")
    dask.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="an existing Dask scheduler, e.g. tcp://HOST:8786 (default: Dask's configured "
        "scheduler-address, else a LocalCluster on this machine)",
    )
    dask.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        metavar="N",
        help="LocalCluster: worker processes, one thread each (default: one per core)",
    )
    dask.add_argument(
        "--dashboard",
        default="127.0.0.1:8787",
        metavar="HOST:PORT",
        help="LocalCluster: where Dask's dashboard listens ('none': no dashboard; default "
        "127.0.0.1:8787, another port if that one is taken)",
    )
    dask.add_argument(
        "--chunk",
        type=positive_int,
        default=None,
        metavar="POINTS",
        help="points per task (default: about 100 runs' worth)",
    )
    p.add_argument("--yes", "-y", action="store_true", help="run a study larger than 20,000 runs")
    p.add_argument(
        "--point",
        type=point_number,
        default=None,
        metavar="N",
        help="print the rig sim command whose rows are point N's, and exit",
    )
    p.set_defaults(func=run)


@contextlib.contextmanager
def _interrupt_on_terminate() -> Iterator[None]:
    """SIGTERM and SIGHUP stop the study as Ctrl-C does: the cluster and its workers are closed,
    the rows so far kept."""

    def handler(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    old = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def run(args: argparse.Namespace) -> int:
    from rig.sweep import study as studies
    from rig.sweep import table

    study = studies.build(
        studies.StudyArgs(
            study=args.study,
            scenario=args.scenario,
            controllers=args.controller,
            fixed=args.overrides,
            vary=args.vary,
            metric=args.metric,
            tolerance=args.tolerance,
            seed=args.seed,
        ),
        DEFAULT_SCENARIO,
    )
    if args.point is not None:
        if args.point >= study.n_points:
            raise ScenarioError(f"--point {args.point}: the study has points 0..{study.n_points - 1}")
        print(study.sim_command(args.point))
        return 0
    fmt: table.Format = "csv" if args.csv or (args.out and args.out.suffix == ".csv") else "parquet"
    out = args.out or Path("sweeps") / f"{study.name}.{fmt}"
    plot_fields = _plot_fields(study, args.plot_fields)
    if study.n_runs > studies.LARGE_RUNS and not args.yes:
        raise ScenarioError(
            f"this study is {study.n_runs:,} runs ({study.n_points:,} points x {len(study.controllers)} "
            f"controllers), more than {studies.LARGE_RUNS:,}: pass --yes to run it"
        )
    if args.restart:
        table.remove(out)
    if out.exists() and not table.journal_dir(out).exists():
        if fmt == "parquet" and table.existing_fingerprint(out) == study.fingerprint:
            print(
                f"{out} already holds this study's rows ({study.n_points:,} points); --restart runs it anew"
            )
            return _after(args, study, out, fmt, plot_fields)
        why = "a CSV table keeps no record of its study" if fmt == "csv" else "it holds other rows"
        raise ScenarioError(f"{out} exists and {why}: --restart replaces it, --out writes elsewhere")
    _check(study)
    journal = table.Journal(out, study)
    done = journal.open()
    todo = [int(p) for p in (~done).nonzero()[0]]
    with _interrupt_on_terminate():
        try:
            if todo:
                _run(args, study, journal, todo, int(done.sum()))
            rows = journal.finish(fmt)
        except KeyboardInterrupt:
            journal.close()
            print(
                f"\ninterrupted: the rows so far are in {table.journal_dir(out)}; "
                "the same command resumes the study",
                file=sys.stderr,
            )
            return 130
        finally:
            journal.close()
            journal.discard_if_empty()
    print(
        f"{out}: {rows:,} rows ({study.n_points:,} points x {len(study.controllers)} controllers "
        "x iterations)"
    )
    return _after(args, study, out, fmt, plot_fields)


def _check(study: Any) -> None:
    from rig.sweep.study import check_points

    bar = _bar(study.n_points, "checking points", "point") if study.n_points >= 5000 else None
    try:
        check_points(study, bar.update if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()


def _bar(total: int, desc: str, unit: str, initial: int = 0) -> Any:
    from tqdm import tqdm

    # disable=None: a bar on a terminal, nothing in a log file
    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit=unit,
        unit_scale=True,
        disable=None,
        file=sys.stderr,
        mininterval=0.5,
        smoothing=0.05,
        dynamic_ncols=True,
    )


def _run(args: argparse.Namespace, study: Any, journal: Any, todo: list[int], n_done: int) -> None:
    from rig.sweep import runner

    dashboard = None if args.dashboard.lower() == "none" else args.dashboard
    t0 = time.perf_counter()
    with runner.cluster(args.scheduler, args.workers, dashboard) as (client, info):
        size = runner.chunk_size(study, len(todo), info.threads, args.chunk)
        n_chunks = -(-len(todo) // size)
        resumed = f", resuming after {n_done:,} points done" if n_done else ""
        print(
            f"study {study.name!r}: {study.n_points:,} points x {len(study.controllers)} controllers "
            f"({', '.join(study.controllers)}){resumed}; {len(todo):,} points in about {n_chunks:,} "
            f"chunks of {size} on {info.what} ({info.threads} threads)",
            flush=True,
        )
        if info.dashboard:
            print(f"dashboard: {info.dashboard}", flush=True)
        bar = _bar(study.n_points, "points", "point", initial=n_done)
        started = time.perf_counter()

        def on_batch(batch: Any) -> None:
            journal.append(batch)
            bar.update(len(set(batch.column("point").to_pylist())))

        try:
            runner.run(client, study, todo, size, info.threads, on_batch)
        finally:
            bar.close()
        ran = time.perf_counter() - started
        workers_peak = runner.peak_rss(client)
    print(
        f"ran {len(todo):,} points ({len(todo) * len(study.controllers):,} runs) in {ran:.1f} s: "
        f"{rate(len(todo) * len(study.controllers), ran)}; {time.perf_counter() - t0:.1f} s "
        f"with the cluster's start and stop; peak RSS {runner.own_peak_rss() / 2**20:.0f} MiB here"
        + (f", {workers_peak / 2**20:.0f} MiB in the largest worker" if workers_peak else ""),
        flush=True,
    )


def rate(runs: int, seconds: float) -> str:
    """Runs per second, to three significant figures (a slow study is not "0 runs/s")."""
    per_s = runs / seconds if seconds > 0 else math.inf
    return f"{per_s:,.0f} runs/s" if per_s >= 100 else f"{per_s:.3g} runs/s"


def _plot_fields(study: Any, text: str | None) -> list[str]:
    names = [d.name for d in study.dims]
    if text is None:
        return names[:2]
    chosen = [t.strip() for t in text.split(",") if t.strip()]
    for c in chosen:
        if c not in names:
            raise ScenarioError(
                f"--plot-fields: `{c}` is not one of the study's dimensions ({', '.join(names)})"
            )
    if not 1 <= len(chosen) <= 2:
        raise ScenarioError("--plot-fields takes one or two dimensions")
    return chosen


def _after(args: argparse.Namespace, study: Any, out: Path, fmt: str, plot_fields: list[str]) -> int:
    from rig.sweep import plots

    summary = plots.summary(study, out, fmt)
    print(summary)
    if args.plot:
        for path in plots.figures(study, out, fmt, plot_fields):
            print(f"figure: {path}")
    return 0
