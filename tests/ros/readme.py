"""The README's command blocks, and a workspace root to run them from as written.

``ros2`` there is a stand-in for ros2cli's ``ros2 run PKG EXE ARGS`` (ros2cli is not installable
from PyPI): it executes ``<prefix>/lib/PKG/EXE ARGS`` of the first prefix on ``AMENT_PREFIX_PATH``
whose ament index has PKG, and nothing else.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import ros_helpers

REPO = ros_helpers.REPO

ROS2 = """#!/bin/sh
# ros2 run PKG EXE [ARGS]: what ros2cli's `ros2 run` does (the executable <prefix>/lib/PKG/EXE of the
# first AMENT_PREFIX_PATH prefix whose ament index has PKG); nothing else of ros2cli.
if [ "$1" != run ]; then echo "ros2 $1: only 'ros2 run' here" >&2; exit 2; fi
pkg=$2; exe=$3; shift 3
IFS=:
for prefix in $AMENT_PREFIX_PATH; do
  if [ -e "$prefix/share/ament_index/resource_index/packages/$pkg" ]; then exec "$prefix/lib/$pkg/$exe" "$@"; fi
done
echo "Package '$pkg' not found" >&2; exit 1
"""


def readme_blocks(sections: tuple[str, ...]) -> list[tuple[str, list[str]]]:
    """(section, command lines) of every ``sh`` block in those README sections, in order."""
    text = (REPO / "README.md").read_text()
    out = []
    for part in re.split(r"^## ", text, flags=re.M)[1:]:
        title = part.splitlines()[0].strip()
        if title not in sections:
            continue
        for block in re.findall(r"```sh\n(.*?)```", part, flags=re.S):
            lines = [ln.strip() for ln in block.splitlines() if ln.strip() and not ln.strip().startswith("#")]
            out.append((title, lines))
    return out


def readme_hosts() -> dict[str, list[str]]:
    """The command lines of the README's two-machine block, by machine ("A", "B"), from its comments."""
    text = (REPO / "README.md").read_text()
    section = re.split(r"^## ", text, flags=re.M)
    body = next(part for part in section if part.startswith("Networking"))
    block = re.search(r"```sh\n(.*?)```", body, flags=re.S).group(1)
    hosts: dict[str, list[str]] = {}
    current = None
    for line in block.splitlines():
        m = re.match(r"#\s*machine\s+([AB])\b", line.strip())
        if m:
            current = m.group(1)
        elif line.strip() and not line.strip().startswith("#"):
            hosts.setdefault(current, []).append(line.strip())
    return hosts


def readme_lines() -> list[str]:
    hosts = readme_hosts()
    return hosts["A"] + hosts["B"]


def make_workspace(tmp_path: Path, **env: str) -> tuple[Path, dict[str, str]]:
    """A workspace root whose src/ilc_qp_ros is this repository, and the environment of a test
    run (``env`` added) with the ``ros2`` stand-in first on PATH."""
    ws = tmp_path / "ws"
    (ws / "src").mkdir(parents=True)
    (ws / "src" / "ilc_qp_ros").symlink_to(REPO)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "ros2").write_text(ROS2)
    (bin_dir / "ros2").chmod(0o755)
    return ws, ros_helpers.ros_env(PATH=os.pathsep.join([str(bin_dir), str(Path(sys.executable).parent),
                                                         os.environ.get("PATH", "")]), **env)
