"""Every generated file in schemas/, and the one command that writes or checks them."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from rig.drive import describe

ROOT = Path(__file__).resolve().parent.parent

GENERATED: dict[str, Callable[[], str]] = {
    "schemas/rig_drive.eds": describe.eds,
    "schemas/rig_bus.dbc": describe.dbc,
}


def write(root: Path = ROOT) -> list[Path]:
    written = []
    for rel, make in GENERATED.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(make().encode("utf-8"))
        written.append(p)
    return written


def drift(root: Path = ROOT) -> list[str]:
    """The generated files whose content on disk differs from what the code generates."""
    return [rel for rel, make in GENERATED.items()
            if not (root / rel).exists() or (root / rel).read_bytes() != make().encode("utf-8")]  # fmt: skip
