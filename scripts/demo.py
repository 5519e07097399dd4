"""`make demo`: the simulator and planner nodes in closed loop over DDS, lockstep.

Prints a metrics table (with the ROS domain id it used), writes the same figures as JSON
and prints that file's path last. The simulator records the run into a bag (rosbag2, MCAP)
next to it; the JSON names it (key ``bag``). The options are the process launcher's
(``tmaml_planner.cli.launcher``); the output goes to runs/demo-<time> in the repository.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import tyro

from tmaml_planner.cli.launcher import LaunchOptions, launch

ROOT = Path(__file__).resolve().parents[1]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo; return the exit code."""
    opts = tyro.cli(LaunchOptions, prog='demo', description=__doc__, args=argv)
    return launch(opts, prog='demo', runs_dir=ROOT / 'runs')


if __name__ == '__main__':
    sys.exit(main())
