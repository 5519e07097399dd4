"""Our message types for bags: a rosbags type store, ros2msg schemas and RIHS01 hashes.

Our message definitions come from the installed ``tmaml_msgs`` package (``share/tmaml_msgs/msg``,
found through the ament index), so the .msg files are the single source; std_msgs and
builtin_interfaces definitions come from their installed packages too when present, else from
rosbags' built-in Jazzy type store.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from intersection_sim.bags.errors import BagError

TOPIC_TYPES: dict[str, str] = {
    'traffic_state': 'tmaml_msgs/msg/TrafficState',
    'accel_cmd': 'tmaml_msgs/msg/AccelCommand',
    'episode_event': 'tmaml_msgs/msg/EpisodeEvent',
}
"""The recorded topics (relative names, as the nodes use them) and their message types."""

OUR_TYPES = ('tmaml_msgs/msg/VehicleState', 'tmaml_msgs/msg/TrafficState',
             'tmaml_msgs/msg/AccelCommand', 'tmaml_msgs/msg/EpisodeEvent')
SEPARATOR = '=' * 80


def short_name(typename: str) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type`` (the form of ``MSG:`` lines)."""
    pkg, _, name = typename.split('/')
    return f'{pkg}/{name}'


def dependencies(store: Typestore, typename: str) -> list[str]:
    """Message types ``typename`` uses, directly or not, depth first, each once."""
    out: list[str] = []

    def visit(name: str) -> None:
        for _, desc in store.fielddefs[name][1]:
            sub = desc[1][0] if desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE) else desc
            if sub[0] == Nodetype.NAME and sub[1] not in out:
                out.append(sub[1])
                visit(sub[1])

    visit(typename)
    return out


def _installed_msg_text(typename: str) -> str | None:
    """Read the installed .msg file of ``typename`` (None when its package is not found)."""
    pkg, _, name = typename.split('/')
    try:
        path = Path(get_package_share_directory(pkg)) / 'msg' / f'{name}.msg'
    except (PackageNotFoundError, ValueError, LookupError):
        return None
    return path.read_text() if path.is_file() else None


@dataclass
class MessageDefinitions:
    """Our message types: a rosbags type store, ros2msg schema texts and RIHS01 hashes."""

    store: Typestore
    texts: dict[str, str]            # typename -> .msg text
    schemas: dict[str, str] = field(default_factory=dict)
    hashes: dict[str, str] = field(default_factory=dict)

    def schema(self, typename: str) -> str:
        """Return the ros2msg schema of ``typename``: its text, then each dependency's."""
        if typename not in self.schemas:
            parts = [self._text(typename)]
            for dep in dependencies(self.store, typename):
                parts.append(f'{SEPARATOR}\nMSG: {short_name(dep)}\n{self._text(dep)}')
            self.schemas[typename] = ''.join(parts)
        return self.schemas[typename]

    def rihs01(self, typename: str) -> str:
        """Return the RIHS01 type hash (what rosidl puts in the type description)."""
        if typename not in self.hashes:
            self.hashes[typename] = self.store.hash_rihs01(typename)
        return self.hashes[typename]

    def _text(self, typename: str) -> str:
        if typename not in self.texts:
            text = _installed_msg_text(typename)
            if text is None:       # rosbags' canonical text of a standard type
                text = self.store.generate_msgdef(typename, ros_version=2)[0].split(
                    SEPARATOR)[0]
            self.texts[typename] = text
        text = self.texts[typename]
        return text if text.endswith('\n') else text + '\n'


@functools.cache
def message_definitions() -> MessageDefinitions:
    """Build (once) the definitions of our types from the installed tmaml_msgs .msg files.

    Raises:
        BagError: tmaml_msgs is not installed or a .msg file does not parse.
    """
    store = get_typestore(Stores.ROS2_JAZZY)
    texts: dict[str, str] = {}
    types: dict[str, Any] = {}
    for name in OUR_TYPES:
        text = _installed_msg_text(name)
        if text is None:
            raise BagError(f'cannot find {name} ({short_name(name)}.msg under '
                           f'share/tmaml_msgs/msg): build and source the workspace (make '
                           f'setup; source scripts/env.sh or ros2_ws/install/setup.bash)')
        texts[name] = text
        try:
            types.update(get_types_from_msg(text, name))
        except Exception as exc:
            raise BagError(f'{name}: the installed .msg file does not parse: {exc}') from exc
    store.register(types)
    return MessageDefinitions(store=store, texts=texts)
