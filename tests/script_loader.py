"""Import a file of ``scripts/`` as a module, for the tests of the scripts."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str, alias: str | None = None) -> ModuleType:
    """Import ``scripts/<name>.py``, registered in ``sys.modules`` as ``alias``.

    A fresh module each call (default alias ``script_<name>``): a test module that patches
    its globals does not reach another's. Registered, so that its dataclasses resolve.
    """
    spec = importlib.util.spec_from_file_location(alias or f'script_{name}',
                                                  ROOT / 'scripts' / f'{name}.py')
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
