"""What a study is: a scenario, its controllers, the fields to vary and what counts as converged.

A study is the product of its dimensions: each varies one field (or several together, such as
K^0's `gains.kp0` and `gains.kd0`) over a list of values, a grid `start:stop:count` (linear or
log) or `count` random values within a range, drawn with a seed. Point p is one combination
(the last dimension varying fastest, as in itertools.product). Its scenario is the base
scenario with `--set`-style assignments (rig.config.override), so a point's rows are those of
`rig sim --set ...` with the same assignments, by construction.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import re
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import msgspec
import numpy as np

from rig.config import Scenario, decode, load, override
from rig.errors import ScenarioError
from rig.scenario import controllers as resolve_controllers

#: a study with more runs (points x controllers) than this needs --yes
LARGE_RUNS = 20_000
#: what counts as converged unless the study says: max |e| below 1 mm on every axis
DEFAULT_TOLERANCE = 1e-3
METRICS = ("max_e", "rms_e")

Metric = Literal["max_e", "rms_e"]


class _Strict(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    pass


class VaryConfig(_Strict, frozen=True):
    """One dimension, as a study file spells it (a `[[vary]]` table)."""

    #: a scenario field, or several that take the same value (e.g. ["gains.kp0", "gains.kd0"])
    field: str | list[str]
    #: the table column's name (default: the field, or the fields joined by "+")
    name: str | None = None
    values: list[Any] | None = None
    #: "start:stop:count"
    grid: str | None = None
    #: "low:high:count": count values drawn uniformly (log-uniformly with scale = "log")
    random: str | None = None
    scale: Literal["linear", "log"] = "linear"
    #: the random values' seed (default: the study's seed)
    seed: int | None = None


class ConvergedConfig(_Strict, frozen=True):
    #: an iteration has converged when this metric is below `tolerance` on every task axis
    metric: Metric = "max_e"
    #: m
    tolerance: float = DEFAULT_TOLERANCE


class StudyConfig(_Strict, frozen=True):
    """A study file."""

    name: str | None = None
    description: str = ""
    #: the scenario TOML, relative to the study file
    scenario: str | None = None
    #: the scenario's controllers to run (default: all)
    controllers: list[str] | None = None
    #: assignments every point gets, as with `rig sim --set`
    set: list[str] = msgspec.field(default_factory=list)
    seed: int = 0
    converged: ConvergedConfig = msgspec.field(default_factory=ConvergedConfig)
    vary: list[VaryConfig] = msgspec.field(default_factory=list)


@dataclass(frozen=True)
class Dimension:
    """One varied quantity: its column name, the fields it sets and its values."""

    name: str
    fields: tuple[str, ...]
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Study:
    name: str
    scenario_path: Path
    #: the scenario file's text: what the workers decode (they need not share this file system)
    scenario_text: str
    controllers: tuple[str, ...]
    fixed: tuple[str, ...]
    dims: tuple[Dimension, ...]
    metric: Metric
    tolerance: float
    #: the length of each varied field that is a vector in the base scenario (a scalar value
    #: sets every entry), so a study is written once for any number of axes or joints
    vector_lengths: dict[str, int] = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return math.prod(len(d.values) for d in self.dims)

    @property
    def n_runs(self) -> int:
        return self.n_points * len(self.controllers)

    def values(self, point: int) -> tuple[Any, ...]:
        """The dimensions' values at point `point` (mixed radix, the last dimension fastest)."""
        out = []
        for d in reversed(self.dims):
            point, k = divmod(point, len(d.values))
            out.append(d.values[k])
        return tuple(reversed(out))

    def assignments(self, point: int) -> list[str]:
        """The `--set` assignments of a point: the study's fixed ones, then each dimension's."""
        out = list(self.fixed)
        for d, v in zip(self.dims, self.values(point), strict=True):
            for f in d.fields:
                n = self.vector_lengths.get(f)
                value = [v] * n if n is not None and _is_number(v) else v
                out.append(f"{f}={toml_value(value)}")
        return out

    def describe(self, point: int) -> str:
        return ", ".join(
            f"{d.name}={toml_value(v)}" for d, v in zip(self.dims, self.values(point), strict=True)
        )

    @functools.cached_property
    def fingerprint(self) -> str:
        """What identifies the study's rows: a resumed or finished table must have been made by
        the same scenario text, controllers, assignments, dimensions and convergence test."""
        what = {
            "format": 1,
            "scenario": self.scenario_text,
            "controllers": self.controllers,
            "fixed": self.fixed,
            "dims": [(d.name, d.fields, [toml_value(v) for v in d.values]) for d in self.dims],
            "metric": self.metric,
            "tolerance": self.tolerance,
        }
        return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]

    @functools.cached_property
    def column_types(self) -> tuple[str, ...]:
        return tuple(column_type(d.values) for d in self.dims)

    def chunk(self, points: Sequence[int]) -> Chunk:
        """A task's points, with what the task needs of the study."""
        return Chunk(
            scenario_text=self.scenario_text,
            source=str(self.scenario_path),
            controllers=self.controllers,
            metric=self.metric,
            tolerance=self.tolerance,
            fingerprint=self.fingerprint,
            dims=tuple(zip((d.name for d in self.dims), self.column_types, strict=True)),
            points=tuple(points),
            values=tuple(self.values(p) for p in points),
            assignments=tuple(tuple(self.assignments(p)) for p in points),
        )

    def sim_command(self, point: int) -> str:
        """The `rig sim` command line whose rows are this point's."""
        import shlex

        parts = ["rig", "sim", "-s", str(self.scenario_path)]
        for c in self.controllers:
            parts += ["-c", c]
        for a in self.assignments(point):
            parts += ["--set", a]
        return shlex.join(parts)


@dataclass(frozen=True)
class Chunk:
    """What a Dask task gets: its points' values and assignments, and the study's small parts.
    Not the dimensions' values: a task would then be as large as the study, and a 100,000-point
    study's tasks would add up to gigabytes."""

    scenario_text: str
    source: str
    controllers: tuple[str, ...]
    metric: Metric
    tolerance: float
    fingerprint: str
    #: (column name, column type) per dimension
    dims: tuple[tuple[str, str], ...]
    points: tuple[int, ...]
    values: tuple[tuple[Any, ...], ...]
    assignments: tuple[tuple[str, ...], ...]


def column_type(values: Sequence[Any]) -> str:
    """A dimension column's type from its values; lists and tables are kept as their TOML text."""
    if all(isinstance(v, bool) for v in values):
        return "bool"
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "int64"
    if all(_is_number(v) for v in values):
        return "float64"
    return "string"


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def toml_value(v: Any) -> str:
    """A value as TOML text, exactly: floats by their shortest round-trip repr."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ScenarioError(f"{v!r} is not a finite number")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise ScenarioError(f"{v!r} cannot be a scenario value")


def apply(raw: dict[str, Any], assignments: Sequence[str]) -> dict[str, Any]:
    """A copy of raw scenario data with the assignments applied (rig.config.override), copying
    only the sections they touch: the base data is parsed once, not once per point."""
    data = dict(raw)
    copied: set[str] = set()
    for a in assignments:
        section = a.partition("=")[0].strip().split(".")[0].split("[")[0]  # joints[2].bus: joints
        if section not in copied and isinstance(data.get(section), dict | list):
            data[section] = copy.deepcopy(data[section])
        copied.add(section)
        override(data, a)
    return data


def scenario_at(raw: dict[str, Any], assignments: Sequence[str], source: str) -> Scenario:
    return decode(apply(raw, assignments), source)


def parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None


# -- dimensions -------------------------------------------------------------------------------

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def _range(text: str, what: str, where: str) -> tuple[float, float, int]:
    m = re.fullmatch(rf"\s*({_NUMBER})\s*:\s*({_NUMBER})\s*:\s*(\d+)\s*", text)
    if not m:
        raise ScenarioError(f"{where}: {what} {text!r} is not start:stop:count")
    a, b, n = float(m.group(1)), float(m.group(2)), int(m.group(3))
    if n < 1:
        raise ScenarioError(f"{where}: {what} {text!r} is empty (count {n})")
    if n > 1 and a == b:
        raise ScenarioError(f"{where}: {what} {text!r} is empty: start and stop are the same")
    return a, b, n


def dimension(v: VaryConfig, index: int, study_seed: int, where: str) -> Dimension:
    """A [[vary]] table's values, checked: exactly one of values, grid or random, not empty."""
    fields = (v.field,) if isinstance(v.field, str) else tuple(v.field)
    if not fields or any(not re.fullmatch(r"[^.=\s]+(\.[^.=\s]+)*", f) for f in fields):
        raise ScenarioError(
            f"{where}: `field` must name scenario fields such as payload.mass (got {v.field!r})"
        )
    name = v.name or "+".join(fields)
    where = f"{where} `{name}`"
    given = [k for k in ("values", "grid", "random") if getattr(v, k) is not None]
    if len(given) != 1:
        raise ScenarioError(f"{where}: give exactly one of values, grid or random (got {given or 'none'})")
    log = v.scale == "log"
    values: list[Any]
    if v.values is not None:
        values = list(v.values)
        if not values:
            raise ScenarioError(f"{where}: `values` is empty")
        if v.scale != "linear":
            raise ScenarioError(f"{where}: `scale` applies to a grid or random range, not to values")
        texts = [toml_value(x) for x in values]
        if len(set(texts)) != len(texts):
            raise ScenarioError(f"{where}: `values` lists a value twice")
    else:
        kind = "grid" if v.grid is not None else "random"
        a, b, n = _range(v.grid if v.grid is not None else v.random, kind, where)  # type: ignore[arg-type]
        if log and (a <= 0 or b <= 0):
            raise ScenarioError(f"{where}: a log {kind} needs positive bounds (got {a:g}:{b:g})")
        if kind == "grid":
            arr = np.geomspace(a, b, n) if log else np.linspace(a, b, n)
        else:
            if a >= b:
                raise ScenarioError(f"{where}: random range {a:g}:{b:g} is empty (low must be below high)")
            # a stream per dimension: two random dimensions with one seed are not the same draws
            rng = np.random.default_rng([v.seed if v.seed is not None else study_seed, index])
            arr = np.exp(rng.uniform(math.log(a), math.log(b), n)) if log else rng.uniform(a, b, n)
        values = [float(x) for x in arr]
    return Dimension(name=name, fields=fields, values=tuple(values))


def parse_vary(text: str) -> VaryConfig:
    """`FIELD=SPEC` from the command line. SPEC: start:stop:count[:log], random:low:high:count[:log],
    a TOML list [a, b], or a, b, c (each a TOML value; a bare word is a string, as with --set).
    FIELD may be several fields joined by + that take the same value."""
    key, sep, spec = text.partition("=")
    key, spec = key.strip(), spec.strip()
    if not sep or not key or not spec:
        raise ScenarioError(f"--vary {text!r} is not FIELD=SPEC (e.g. payload.mass=0:4:9)")
    fields: str | list[str] = key.split("+") if "+" in key else key
    scale: Literal["linear", "log"] = "linear"
    if spec.endswith(":log"):
        scale, spec = "log", spec.removesuffix(":log")
    if spec.startswith("random:"):
        return VaryConfig(field=fields, random=spec.removeprefix("random:"), scale=scale)
    if re.fullmatch(rf"\s*{_NUMBER}\s*:\s*{_NUMBER}\s*:.*", spec):
        return VaryConfig(field=fields, grid=spec, scale=scale)
    if scale == "log":
        raise ScenarioError(f"--vary {text!r}: `:log` applies to a grid or a random range")
    items = [spec] if spec.startswith("[") else [s for s in spec.split(",")]
    values: list[Any] = []
    for item in items:
        try:
            value = tomllib.loads(f"v = {item.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = item.strip()
        values.extend(value if spec.startswith("[") and isinstance(value, list) else [value])
    return VaryConfig(field=fields, values=values)


# -- building a study -------------------------------------------------------------------------


@dataclass
class StudyArgs:
    """What the command line adds to (or says instead of) a study file."""

    study: Path | None = None
    scenario: Path | None = None
    controllers: list[str] = field(default_factory=list)
    fixed: list[str] = field(default_factory=list)
    vary: list[str] = field(default_factory=list)
    metric: Metric | None = None
    tolerance: float | None = None
    seed: int | None = None


def read_study_file(path: Path) -> StudyConfig:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"cannot read study {path}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"study {path} is not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    data = parse_toml(text, str(path))
    try:
        return msgspec.convert(data, type=StudyConfig)
    except msgspec.ValidationError as exc:
        msg = re.sub(r" - at `\$\.?([^`]*)`$", r" in field `\1`", str(exc))
        raise ScenarioError(f"{path}: {msg}") from None


def build(args: StudyArgs, default_scenario: Path) -> Study:
    """The study the file and the flags say, its dimensions checked (the points are checked by
    `check_points`). Raises ScenarioError naming what is wrong."""
    cfg = read_study_file(args.study) if args.study is not None else StudyConfig()
    where = str(args.study) if args.study is not None else "--vary"
    if args.scenario is not None:
        scenario_path = args.scenario
    elif cfg.scenario is not None:
        scenario_path = (args.study.parent if args.study is not None else Path()) / cfg.scenario
    else:
        scenario_path = default_scenario
    base = load(scenario_path)  # a broken scenario file fails here, named as rig sim names it
    scenario_text = scenario_path.read_text(encoding="utf-8")
    seed = args.seed if args.seed is not None else cfg.seed
    varies = [(where, v) for v in cfg.vary] + [("--vary", parse_vary(t)) for t in args.vary]
    if not varies:
        raise ScenarioError("nothing to vary: give a study file with [[vary]] tables, or --vary FIELD=SPEC")
    dims = tuple(dimension(v, i, seed, w) for i, (w, v) in enumerate(varies))
    names = [d.name for d in dims]
    for d in dims:
        if names.count(d.name) > 1:
            raise ScenarioError(f"`{d.name}` is varied twice: give each dimension once")
    fields = [f for d in dims for f in d.fields]
    dup = next((f for f in fields if fields.count(f) > 1), None)
    if dup is not None:
        raise ScenarioError(f"field `{dup}` is set by two dimensions")
    fixed = tuple(cfg.set) + tuple(args.fixed)
    raw = parse_toml(scenario_text, str(scenario_path))
    with_fixed = scenario_at(raw, fixed, f"{scenario_path} (with {' '.join(fixed)})") if fixed else base
    chosen = args.controllers or cfg.controllers or list(with_fixed.controllers)
    resolve_controllers(with_fixed, chosen)  # an unknown controller: one line, now
    metric = args.metric or cfg.converged.metric
    tolerance = args.tolerance if args.tolerance is not None else cfg.converged.tolerance
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ScenarioError(f"the convergence tolerance must be a number > 0 (got {tolerance!r})")
    builtins = msgspec.to_builtins(with_fixed)
    lengths = {}
    for f in fields:
        current = _at(builtins, f)
        if isinstance(current, list | tuple):
            lengths[f] = len(current)
    dims = tuple(_typed(d, builtins) for d in dims)
    name = cfg.name or (args.study.stem if args.study is not None else "sweep")
    return Study(
        name=name,
        scenario_path=scenario_path,
        scenario_text=scenario_text,
        controllers=tuple(chosen),
        fixed=fixed,
        dims=dims,
        metric=metric,
        tolerance=float(tolerance),
        vector_lengths=lengths,
    )


def _at(node: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _typed(d: Dimension, builtins: dict[str, Any]) -> Dimension:
    """Grid and random values for an integer field made whole (sim.delay=0:3:4 is 0, 1, 2, 3),
    refused where they are not."""
    if not all(
        isinstance(_at(builtins, f), int) and not isinstance(_at(builtins, f), bool) for f in d.fields
    ):
        return d
    if not all(isinstance(v, float) for v in d.values):
        return d
    whole = []
    for v in d.values:
        if abs(v - round(v)) > 1e-9 * max(1.0, abs(v)):
            raise ScenarioError(f"`{d.name}` is a whole number, but its range gives {v!r}")
        whole.append(round(v))
    if len(set(whole)) != len(whole):
        raise ScenarioError(f"`{d.name}` is a whole number, and its range gives a value twice")
    return Dimension(d.name, d.fields, tuple(whole))


def check_points(study: Study, progress: Callable[[int], None] | None = None) -> None:
    """Decode every point's scenario and resolve its controllers, so that a value the scenario
    refuses (alone or with the others: trial.duration must be whole periods) stops the study
    in one line before any work. Each dimension's values alone first: the usual mistake is
    then found at once even in a large study."""
    raw = parse_toml(study.scenario_text, str(study.scenario_path))
    source = str(study.scenario_path)
    for d in study.dims:
        for v in d.values:
            _check(study, raw, list(study.fixed) + _one(study, d, v), source, f"{d.name}={toml_value(v)}")
    for p in range(study.n_points):
        _check(study, raw, study.assignments(p), source, f"point {p} ({study.describe(p)})")
        if progress is not None and (p + 1) % 1000 == 0:
            progress(1000)


def _one(study: Study, d: Dimension, v: Any) -> list[str]:
    out = []
    for f in d.fields:
        n = study.vector_lengths.get(f)
        out.append(f"{f}={toml_value([v] * n if n is not None and _is_number(v) else v)}")
    return out


def _check(study: Study, raw: dict[str, Any], assignments: list[str], source: str, what: str) -> None:
    try:
        s = scenario_at(raw, assignments, source)
        resolve_controllers(s, study.controllers)
    except ScenarioError as exc:
        raise ScenarioError(f"{what}: {exc}") from None


def chunks(points: Sequence[int] | np.ndarray, size: int) -> Iterator[list[int]]:
    """Runs of consecutive point numbers, at most `size` long: a resumed study's chunks never span
    a point already done, so every chunk is a contiguous range and the table can be written in
    point order."""
    run: list[int] = []
    for p in points:
        p = int(p)
        if run and (p != run[-1] + 1 or len(run) == size):
            yield run
            run = []
        run.append(p)
    if run:
        yield run
