"""ROS 2 message definitions as rosbag2 (jazzy) stores them in an MCAP
schema record, and their type hashes, without importing ROS.

A ``ros2msg`` schema of type ``pkg/msg/Type`` is that type's ``.msg`` text
followed, for every message type it depends on (recursively, sorted by
name), by a line of 80 ``=``, a line ``MSG: pkg/Dep`` and the dependency's
``.msg`` text.  The ``.msg`` files and the ``RIHS01_…`` hashes (in
``<Type>.json``) come from ``<prefix>/share/<pkg>/msg/`` of an installed ROS
(the PyPI wheels put them under ``sys.prefix``; ``AMENT_PREFIX_PATH`` is
searched too where it is set).  Without ROS, :data:`EMBEDDED` holds the one
definition the offline tools must write themselves (``std_msgs/msg/Float32``,
for ``bag redistribute`` of a bag that has no reward topic yet); every other
schema is copied from the bag being read.
"""

from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

SEPARATOR = "=" * 80
PRIMITIVES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string wstring".split()
)


@dataclass(frozen=True)
class MessageDefinition:
    """``name`` (``pkg/msg/Type``), the full ``ros2msg`` schema text and the ``RIHS01_…`` type hash."""

    name: str
    schema: str
    type_hash: str


# std_msgs/msg/Float32 of ros-jazzy-common-interfaces (Apache-2.0), verbatim.
_FLOAT32_MSG = """# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

float32 data
"""
EMBEDDED = {
    "std_msgs/msg/Float32": MessageDefinition(
        "std_msgs/msg/Float32",
        _FLOAT32_MSG,
        "RIHS01_7170d3d8f841f7be3172ce5f4f59f3a4d7f63b0447e8b33327601ad64d83d6e2",
    ),
}


def split_name(name: str) -> tuple[str, str]:
    """``pkg/msg/Type`` or ``pkg/Type`` -> ``(pkg, Type)``; raises ``ValueError`` naming a bad name."""
    parts = name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        parts = [parts[0], parts[2]]
    if len(parts) != 2 or not all(parts):
        raise ValueError(f"message type {name!r} is not of the form pkg/msg/Type")
    return parts[0], parts[1]


def share_dirs() -> list[Path]:
    """Where ``share/<pkg>/msg/`` folders may be: ``sys.prefix`` first, then ``AMENT_PREFIX_PATH``."""
    prefixes = [sys.prefix, *filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep))]
    return [Path(p) / "share" for p in dict.fromkeys(prefixes)]


def _msg_file(pkg: str, typ: str, suffix: str) -> Path:
    for share in share_dirs():
        path = share / pkg / "msg" / f"{typ}{suffix}"
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"no {pkg}/msg/{typ}{suffix} under {', '.join(str(s) for s in share_dirs())} (is the ROS package installed?)"
    )


def dependencies(text: str, pkg: str) -> list[str]:
    """The message types (``pkg/Type``) the fields of one ``.msg`` text use directly."""
    deps = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if re.match(r"^\S+\s+\w+\s*=", line):
            continue  # a constant, always of a primitive type
        field_type = line.split()[0]
        base = re.sub(r"\[.*\]$", "", field_type).split("<=")[0]
        if base in PRIMITIVES:
            continue
        deps.append(base if "/" in base else f"{pkg}/{base}")
    return deps


def load(name: str) -> MessageDefinition:
    """The definition of ``name`` from the installed ``.msg``/``.json`` files, else :data:`EMBEDDED`."""
    pkg, typ = split_name(name)
    full = f"{pkg}/msg/{typ}"
    try:
        root = _msg_file(pkg, typ, ".msg").read_text()
        hashes = json.loads(_msg_file(pkg, typ, ".json").read_text())["type_hashes"]
    except FileNotFoundError:
        if full in EMBEDDED:
            return EMBEDDED[full]
        raise
    type_hash = next(h["hash_string"] for h in hashes if h["type_name"] == full)
    texts: dict[str, str] = {}
    todo = dependencies(root, pkg)
    while todo:
        dep = todo.pop()
        if dep in texts:
            continue
        dep_pkg, dep_typ = split_name(dep)
        texts[dep] = _msg_file(dep_pkg, dep_typ, ".msg").read_text()
        todo += dependencies(texts[dep], dep_pkg)
    schema = root + "".join(f"\n{SEPARATOR}\nMSG: {dep}\n{texts[dep]}" for dep in sorted(texts))
    return MessageDefinition(full, schema, type_hash)
