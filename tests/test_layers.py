"""Layers: rclpy is imported only by the node layer (a ``nodes/`` sub-package).

Every other module of intersection_sim and tmaml_planner (the pure core, learning, recorded
data, command-line tools) is checked twice: its source has no ``import rclpy`` /
``from rclpy... import`` statement anywhere, also inside a function (a lazy import the
import check below cannot see), and importing it in a fresh interpreter does not load rclpy
(an import through another module). Launch files live outside the Python packages and are
not checked.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {name: ROOT / 'ros2_ws' / 'src' / name / name
            for name in ('intersection_sim', 'tmaml_planner')}
NODE_LAYER = 'nodes'


def core_modules() -> dict[str, Path]:
    """Map the name of every module outside a ``nodes/`` sub-package to its source file."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES.values():
        for path in sorted(pkg.rglob('*.py')):
            parts = path.relative_to(pkg.parent).with_suffix('').parts
            if NODE_LAYER in parts:
                continue
            if parts[-1] == '__init__':
                parts = parts[:-1]
            out['.'.join(parts)] = path
    return out


def rclpy_imports(source: str, filename: str = '<source>') -> list[str]:
    """Return ``line N: statement`` of each import of rclpy (or rclpy.*) in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        if any(n == 'rclpy' or n.startswith('rclpy.') for n in names):
            found.append(f'line {node.lineno}: {ast.unparse(node)}')
    return found


def test_the_scan_finds_top_level_and_lazy_imports_of_rclpy() -> None:
    source = ('import os\nimport rclpy.node as rn\n\n\ndef f():\n    from rclpy.qos import '
              'QoSProfile\n    import rclpyx\n    from . import rclpy\n')
    assert rclpy_imports(source) == ['line 2: import rclpy.node as rn',
                                     'line 6: from rclpy.qos import QoSProfile']


def test_the_core_module_list_covers_each_layer_and_leaves_out_the_nodes() -> None:
    mods = core_modules()
    for expected in ('intersection_sim', 'intersection_sim.bags', 'intersection_sim.bags.reader',
                     'intersection_sim.runner', 'tmaml_planner.learning.bag_training',
                     'tmaml_planner.recorded.replay', 'tmaml_planner.cli.bag_eval'):
        assert expected in mods, expected
    assert not [m for m in mods if '.nodes' in m]
    assert (PACKAGES['intersection_sim'] / 'nodes' / 'sim_node.py').is_file()


@pytest.mark.parametrize('module', sorted(core_modules()))
def test_no_rclpy_import_statement_outside_the_node_layer(module: str) -> None:
    path = core_modules()[module]
    found = rclpy_imports(path.read_text(), str(path))
    assert not found, (f'{path.relative_to(ROOT)} imports rclpy ({"; ".join(found)}): only '
                       f'modules under a nodes/ sub-package may; move the ROS part there')


def test_importing_the_core_does_not_load_rclpy() -> None:
    """Import each module in one fresh interpreter; name the first one that loads rclpy."""
    mods = sorted(core_modules())
    code = (
        'import importlib, json, sys\n'
        'for m in json.loads(sys.argv[1]):\n'
        '    importlib.import_module(m)\n'
        '    loaded = sorted(k for k in sys.modules if k == "rclpy" or k.startswith("rclpy."))\n'
        '    if loaded:\n'
        '        sys.exit(f"importing {m} loaded {loaded[:5]}: only modules under a nodes/ '
        'sub-package may import rclpy")\n'
    )
    path = os.pathsep.join([str(p.parent) for p in PACKAGES.values()]
                           + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep)
                              if p])
    env = dict(os.environ, PYTHONPATH=path, OMP_NUM_THREADS='1')
    res = subprocess.run([sys.executable, '-c', code, json.dumps(mods)], capture_output=True,
                         text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
