"""Offered QoS profiles as rosbag2 (jazzy, bag format 9) stores them: the
:class:`Qos` of a channel, its YAML (``offered_qos_profiles``), and the YAML
of the ``rosbag2`` metadata record, written and read with PyYAML.

The YAML is written as yaml-cpp writes it for rosbag2: block style,
sequences indented under their key, ``~`` for null, double quotes where a
string needs quotes.  Any valid YAML is read (block or flow style), and the
integer enums of rosbag2 before version 9 too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import yaml

from hrudder_core.topics import Topic

#: rmw's "infinite" duration (RMW_DURATION_INFINITE), as rosbag2 writes it: 2^63 - 1 ns.
INFINITE_NS = 2**63 - 1


@dataclass(frozen=True)
class Qos:
    """One offered QoS profile, in rosbag2's (version 9) vocabulary.

    Enums are lower-case strings (``keep_last``/``keep_all``,
    ``reliable``/``best_effort``, ``volatile``/``transient_local``,
    ``automatic``/``manual_by_topic``, ``system_default``, ``unknown``);
    durations are nanoseconds, :data:`INFINITE_NS` for infinite.
    """

    history: str = "keep_all"
    depth: int = 0
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = INFINITE_NS
    lifespan_ns: int = INFINITE_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = INFINITE_NS
    avoid_ros_namespace_conventions: bool = False

    def as_dict(self) -> dict:
        def duration(ns: int) -> dict:
            return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

        return {
            "history": self.history,
            "depth": self.depth,
            "reliability": self.reliability,
            "durability": self.durability,
            "deadline": duration(self.deadline_ns),
            "lifespan": duration(self.lifespan_ns),
            "liveliness": self.liveliness,
            "liveliness_lease_duration": duration(self.liveliness_lease_duration_ns),
            "avoid_ros_namespace_conventions": self.avoid_ros_namespace_conventions,
        }


#: The topic table's QoS kinds as their publishers offer them: reliable, keep-all ...
STREAM_QOS = Qos()
#: ... ``returns`` also transient-local ...
RETURNS_QOS = Qos(durability="transient_local")
#: ... and ``diagnostics`` the ROS default (keep last 10, reliable, volatile).
DIAGNOSTICS_QOS = Qos(history="keep_last", depth=10)
OFFERED = {"stream": STREAM_QOS, "returns": RETURNS_QOS, "diagnostics": DIAGNOSTICS_QOS}


def offered(topic: Topic) -> Qos:
    """The profile a publisher of ``topic`` offers (its QoS kind)."""
    return OFFERED[topic.qos]


class _Dumper(yaml.SafeDumper):
    """yaml-cpp's block style: a sequence indented under its key, ``~``, double quotes."""

    def increase_indent(self, flow: bool = False, indentless: bool = False):
        return super().increase_indent(flow, False)

    def choose_scalar_style(self):
        style = super().choose_scalar_style()
        return '"' if style == "'" else style


_Dumper.add_representer(type(None), lambda dumper, _: dumper.represent_scalar("tag:yaml.org,2002:null", "~"))


def to_yaml(value) -> str:
    """``value`` (dicts, lists, strings, numbers, booleans, None) as block-style YAML, no final newline."""
    return yaml.dump(value, Dumper=_Dumper, sort_keys=False, default_flow_style=False, allow_unicode=True,
                     width=2**31 - 1).rstrip("\n")


def qos_yaml(profiles: Iterable[Qos]) -> str:
    """The ``offered_qos_profiles`` channel metadata string."""
    return to_yaml([q.as_dict() for q in profiles])


# rosbag2 before version 9 wrote the enums as rmw's integers.
_ENUMS = {
    "history": ("system_default", "keep_last", "keep_all", "unknown"),
    "reliability": ("system_default", "reliable", "best_effort", "unknown", "best_available"),
    "durability": ("system_default", "transient_local", "volatile", "unknown", "best_available"),
    "liveliness": ("system_default", "automatic", "manual_by_node", "manual_by_topic", "unknown", "best_available"),
}


def parse_qos_yaml(text: str) -> list[Qos]:
    """The profiles of an ``offered_qos_profiles`` string (a YAML list of maps,
    durations as ``sec``/``nsec`` maps; empty: none); raises ``ValueError``
    naming what it cannot read."""
    try:
        items = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError as err:
        raise ValueError(f"offered_qos_profiles: not YAML ({err})") from None
    if not items:
        return []
    if not isinstance(items, list) or not all(isinstance(item, dict) for item in items):
        raise ValueError(f"offered_qos_profiles: not a list of maps: {text[:80]!r}")
    try:
        return [_qos_from(item) for item in items]
    except (AttributeError, TypeError, ValueError) as err:
        raise ValueError(f"offered_qos_profiles: cannot read {text[:80]!r} ({err})") from None


def _qos_from(item: dict) -> Qos:
    def enum(name: str) -> str:
        value = str(item.get(name, "unknown"))
        return _ENUMS[name][int(value)] if value.isdigit() and int(value) < len(_ENUMS[name]) else value

    def ns(name: str) -> int:
        d = item.get(name) or {}
        return int(d.get("sec", 0)) * 1_000_000_000 + int(d.get("nsec", 0)) if d else INFINITE_NS

    return Qos(
        history=enum("history"), depth=int(item.get("depth", 0)), reliability=enum("reliability"),
        durability=enum("durability"), deadline_ns=ns("deadline"), lifespan_ns=ns("lifespan"),
        liveliness=enum("liveliness"), liveliness_lease_duration_ns=ns("liveliness_lease_duration"),
        avoid_ros_namespace_conventions=str(item.get("avoid_ros_namespace_conventions", False)).lower() == "true",
    )
