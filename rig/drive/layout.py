"""Which drive is on which CAN bus, as plain data: the joints' buses and node ids, checked.

A drive is known by its joint (its place in the arm's order); on the wire it is its node id on
its bus. The same node id on two buses is two drives (CANopen addresses nodes per bus); twice on
one bus it is a conflict. Buses are numbered in the order the arm's joints first name them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

#: the bus of joints that name none (one bus, as the paper's rig has)
DEFAULT_BUS = "can"


@dataclass(frozen=True)
class BusLayout:
    #: the buses, in the order the joints first name them
    names: tuple[str, ...]
    #: each joint's bus, as an index into names
    joint_bus: tuple[int, ...]
    #: each joint's drive's node id
    nodes: tuple[int, ...]

    @classmethod
    def of(
        cls, nodes: Sequence[int], buses: Sequence[str | None] | None = None, names: Sequence[str] = ()
    ) -> BusLayout:
        """The layout of drives with these node ids on these buses (one per joint; None, or no
        buses at all: DEFAULT_BUS); names: the joints', for the refusal. ValueError, in one
        line, for two drives with one node id on one bus."""
        joint_buses = [b or DEFAULT_BUS for b in (buses or [None] * len(nodes))]
        if len(joint_buses) != len(nodes):
            raise ValueError(f"{len(nodes)} node ids but {len(joint_buses)} buses")
        order = tuple(dict.fromkeys(joint_buses))
        layout = cls(order, tuple(order.index(b) for b in joint_buses), tuple(nodes))
        if (clash := layout.clash(names)) is not None:
            raise ValueError(clash)
        return layout

    def clash(self, names: Sequence[str] = ()) -> str | None:
        """Two drives with one node id on one bus, said in one line; None if there are none."""
        seen: dict[tuple[int, int], int] = {}
        for j, key in enumerate(zip(self.joint_bus, self.nodes, strict=True)):
            if key in seen:
                first = seen[key]
                who = (
                    f"joints {names[first]} and {names[j]}"
                    if len(names) == len(self.nodes)
                    else f"joints {first + 1} and {j + 1}"
                )
                if self.names == (DEFAULT_BUS,):
                    return f"{who} have one node id {key[1]}: the drives need distinct node ids"
                bus = self.names[key[0]]
                return (
                    f"{who} have one node id {key[1]} on bus {bus}: "
                    "the drives on one bus need distinct node ids"
                )
            seen[key] = j
        return None

    @property
    def count(self) -> int:
        return len(self.names)

    def joints_on(self, bus: int) -> tuple[int, ...]:
        """The joints whose drives are on this bus, in the arm's order."""
        return tuple(j for j, b in enumerate(self.joint_bus) if b == bus)

    def nodes_on(self, bus: int) -> tuple[int, ...]:
        """The node ids on this bus, in the arm's order."""
        return tuple(self.nodes[j] for j in self.joints_on(bus))

    def joint_buses(self) -> tuple[str, ...]:
        """Each joint's bus by name."""
        return tuple(self.names[b] for b in self.joint_bus)

    def describe(self, bus: int) -> str:
        """'bus a' (nothing for a rig of one default bus): for messages that name a bus."""
        return "" if self.names == (DEFAULT_BUS,) else f"bus {self.names[bus]}"


def transports(given: Sequence[str], layout: BusLayout, joint_names: Sequence[str] = ()) -> dict[str, str]:
    """Each bus's transport from `--can` as given (each BUS=SPEC, or one bare SPEC for a layout
    of one bus), in the layout's order. ValueError, in one line, for a joint on a bus not given,
    a transport for a bus no joint is on, a bus given twice or two buses given one transport."""
    out: dict[str, str] = {}
    names = ", ".join(layout.names)
    for item in given:
        bus, sep, spec = item.partition("=")
        if not sep or ":" in bus:  # a spec (socketcan:vcan0) never holds '=', a bus name never ':'
            if layout.count != 1:
                raise ValueError(
                    f"--can {item} names no bus, and the joints are on buses {names}: "
                    "give --can BUS=SPEC for each"
                )
            bus, spec = layout.names[0], item
        if bus not in layout.names:
            raise ValueError(f"--can {item}: no joint is on bus {bus} (the joints' buses: {names})")
        if not spec:
            raise ValueError(f"--can {item}: no transport given for bus {bus}")
        if bus in out:
            raise ValueError(f"--can {item}: bus {bus} is given twice")
        out[bus] = spec
    for j, b in enumerate(layout.joint_bus):
        bus = layout.names[b]
        if given and bus not in out:
            who = joint_names[j] if len(joint_names) == len(layout.nodes) else f"{j + 1}"
            raise ValueError(f"joint {who} is on bus {bus}, which no --can gives: give --can {bus}=SPEC")
    return {b: out[b] for b in layout.names if b in out}


def shared_transport(specs: dict[str, str]) -> str | None:
    """Two buses given one transport, said in one line (None if each has its own): they would be
    one wire, on which their drives' frames mix."""
    seen: dict[str, str] = {}
    for bus, spec in specs.items():
        if spec in seen:
            return (
                f"--can: buses {seen[spec]} and {bus} are given one transport ({spec}): "
                "each bus needs its own"
            )
        seen[spec] = bus
    return None
