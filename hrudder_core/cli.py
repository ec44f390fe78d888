"""The argument types and option groups the command lines share
(``python -m hrudder_core.evaluate``, ``plot``, and whichever CLI needs them).

Each type turns one command-line word into a checked value, or raises
``argparse.ArgumentTypeError`` with the message of the function that owns the
rule (:func:`hrudder_core.evaluation.protocol.check_train_size`,
:meth:`hrudder_core.models.Method.parse`,
:func:`hrudder_core.envs.keychest.parse_override`), so argparse prints it
and exits with code 2.

Example:
    >>> import argparse
    >>> parser = argparse.ArgumentParser()
    >>> add_env_options(parser, default="pomdp-k1-p0-r0")
    >>> args = parser.parse_args(["--set", "horizon=40"])
    >>> environment(args.env, args.overrides)[0]
    'pomdp-k1-p0-r0 horizon=40'
    >>> train_size("8"), assignment("updates=5"), csv_list(int)("8,32"), at_least(1)("3")
    (8, ('updates', 5), [8, 32], 3)
    >>> prog("hrudder_core.train", argv0="/usr/bin/hrudder-train"), prog("hrudder_core.train", argv0="train.py")
    ('hrudder-train', 'python -m hrudder_core.train')
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Callable

from hrudder_core.envs.keychest import VERSIONS, KeyChestConfig, make_config, parse_override


def prog(module: str, argv0: str | None = None) -> str:
    """The program name for usage lines: the console script's name when started as one
    (``hrudder-train``, a ROS package's ``demo``), else ``python -m MODULE`` (argparse's
    default would be the file name, ``train.py``, which is not a command a user can type)."""
    name = os.path.basename(sys.argv[0] if argv0 is None else argv0)
    return f"python -m {module}" if name.endswith(".py") or name in ("", "-c", "-m") else name


def checked(check: Callable[[str], Any]) -> Callable[[str], Any]:
    """``check`` as an argparse type: its ``ValueError`` becomes the argument's error."""

    def parse(text: str) -> Any:
        try:
            return check(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return parse


# The protocol and the model registry bring torch: imported when a value is parsed, so that
# every CLI's --help, and `bag info`, start without it.
def _train_size(text: str) -> int:
    from hrudder_core.evaluation.protocol import check_train_size

    return check_train_size(int(text))


def _method(text: str) -> str:
    from hrudder_core.models import Method

    return str(Method.parse(text))


def _version(text: str) -> str:
    if text not in VERSIONS:
        raise ValueError(f"unknown key-chest version {text!r}; known: {', '.join(VERSIONS)}")
    return text


def _assignment(text: str) -> tuple[str, Any]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise ValueError(f"{text!r} is not NAME=VALUE")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"must be a probability in [0, 1], got {value}")
    return value


def at_least(low: int) -> Callable[[str], int]:
    """An integer ``>= low`` as an argparse type, e.g. ``at_least(1)`` for a count of folds or workers."""

    def parse(text: str) -> int:
        value = int(text)
        if value < low:
            raise ValueError(f"must be >= {low}, got {value}")
        return value

    return checked(parse)


def _grid_axis(text: str) -> tuple[str, list]:
    name, sep, values = text.partition("=")
    if not sep or not values:
        raise ValueError(f"grid axis {text!r} is not NAME=V1,V2,...")
    return name, [json.loads(v) for v in values.split(",")]


#: An even size ``>= 2`` (a balanced set of episodes).
train_size = checked(_train_size)
#: A method name (``hopfield:HISTORY:MAPPING``, ``lstm-rudder:HISTORY``, optionally ``@LR``), canonical spelling.
method = checked(_method)
#: The name of one of the 16 key-chest versions.
version = checked(_version)
#: An environment override ``PARAM=VALUE``, typed by the parameter.
env_override = checked(parse_override)
#: A hyper-parameter ``NAME=VALUE``: the value as JSON where it parses, else the text.
assignment = checked(_assignment)
#: A probability in ``[0, 1]``, e.g. an exploration rate.
probability = checked(_probability)
#: A grid axis ``NAME=V1,V2,...`` of JSON values.
grid_axis = checked(_grid_axis)


def csv_list(kind: Callable[[str], Any]) -> Callable[[str], list]:
    """A comma-separated list, each item parsed by ``kind``."""

    def parse(text: str) -> list:
        return [kind(part) for part in text.split(",") if part]

    return parse


def add_env_options(
    p: argparse.ArgumentParser,
    default: str | None = None,
    required: bool = False,
    env_help: str = "a paper version, e.g. pomdp-k1-p0-r0",
) -> None:
    """``--env VERSION`` and the repeatable ``--set PARAM=VALUE`` (dest ``overrides``)."""
    p.add_argument("--env", type=version, default=default, required=required, help=env_help)
    p.add_argument("--set", dest="overrides", type=env_override, action="append", default=[], metavar="PARAM=VALUE",
                   help="override an environment parameter by its spec name (repeatable)")  # fmt: skip


def add_hyperparameter_options(p: argparse.ArgumentParser, parse, suffix: str, metavar: str, what: str) -> None:
    """Repeatable ``--model`` and ``--train`` options (dest ``model_SUFFIX``, ``train_SUFFIX``)."""
    for kind in ("model", "train"):
        p.add_argument(f"--{kind}", dest=f"{kind}_{suffix}", type=parse, action="append", default=[],
                       metavar=metavar, help=f"{'model' if kind == 'model' else 'training'} {what}")  # fmt: skip


def add_jobs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--jobs", type=at_least(1), default=os.cpu_count() or 1, help="worker processes")


def environment(env: str, overrides: list[tuple[str, Any]]) -> tuple[str, KeyChestConfig]:
    """The configuration of ``--env`` with its ``--set`` overrides, and its label for titles."""
    values = dict(overrides)
    return env + "".join(f" {k}={v}" for k, v in values.items()), make_config(env, **values)
