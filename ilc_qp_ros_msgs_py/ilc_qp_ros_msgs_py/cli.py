"""Command-line conventions shared by the project's executables."""

from __future__ import annotations

import sys
from typing import Iterable


def wants_help(argv: list[str] | None = None) -> bool:
    """True when ``-h``/``--help`` stands among the non-ROS arguments (``--ros-args ...`` excluded)."""
    args = list(sys.argv if argv is None else argv)[1:]
    if "--ros-args" in args:
        args = args[: args.index("--ros-args")]
    return any(a in ("-h", "--help") for a in args)


def print_usage(prog: str, summary: str, options: Iterable[tuple[str, object, str]] = ()) -> None:
    """Print ``usage: PROG ...``, a summary line and one line per ROS parameter (name, default, text)."""
    print(f"usage: {prog} [-h] [--ros-args [--params-file FILE] [-p NAME:=VALUE ...]]\n")
    print(summary.strip() + "\n")
    rows = list(options)
    if rows:
        print("ROS parameters:")
        for name, default, text in rows:
            print(f"  {name:<26} {default!r:<14} {text}")
