"""Test set-up: the pure core is imported from the source tree, no build needed."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for pkg in ('intersection_sim', 'tmaml_planner'):
    src = str(ROOT / 'ros2_ws' / 'src' / pkg)
    if src not in sys.path:
        sys.path.insert(0, src)
