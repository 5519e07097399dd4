"""``ros2 run tmaml_planner bag_info BAG``: what a bag holds (the pip-only ``ros2 bag info``).

Prints, for a bag directory or an .mcap file, every topic with its type and message count,
the duration (first to last log time) with start and end, whether the bag is complete or was
recovered (a truncated bag, a damaged chunk dropped: the warnings say what was lost), and the
episodes recorded on ``episode_event`` (id, outcome, steps, simulated time, seed, layout,
policy) with the count per outcome; the warnings last. ``--json`` prints the same as one
JSON object instead (the warnings then also go to stderr, one ``bag_info: warning: ...`` line
each). A bag that cannot be read at all ends with one ``bag_info: error: ...`` line on stderr
and exit code 2, never a traceback.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from intersection_sim.bags import BagError, bag_info, format_bag_info

PROG = 'bag_info'
EXIT_BAD_INPUT = 2


@dataclass(frozen=True)
class BagInfoCommand:
    """Print a bag's topics, message counts, duration, status and recorded episodes.

    Attributes:
        bag: a bag directory (metadata.yaml and .mcap files) or an .mcap file.
        json: print one JSON object instead of the text.
    """

    bag: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar='BAG')]
    json: bool = False


def parse_args(argv: Sequence[str] | None = None) -> BagInfoCommand:
    """Parse the command line (``--help`` and usage errors exit, as argparse does)."""
    return tyro.cli(BagInfoCommand, prog=PROG, description=__doc__, args=argv)


def run(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv``, print the bag's description; return the exit code."""
    args = parse_args(argv)
    try:
        info = bag_info(args.bag)
    except BagError as exc:
        print(f'{PROG}: error: {" ".join(str(exc).split())}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        print(f'{PROG}: error: {args.bag}: {" ".join(str(exc).split())} (check the path and '
              f'its permissions)', file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.json:
        for w in info.warnings:
            print(f'{PROG}: warning: {" ".join(w.split())}', file=sys.stderr)
        print(json.dumps(info.as_dict(), indent=2))
    else:
        print(format_bag_info(info))
    return 0


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of ``ros2 run tmaml_planner bag_info`` (exit code 2 on a bad bag)."""
    try:
        code = run(argv)
    except KeyboardInterrupt:
        code = 130
    raise SystemExit(code)


if __name__ == '__main__':
    main()
