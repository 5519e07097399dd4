"""rosbag2 (MCAP storage) recording and reading of the simulator's topics, without rclpy.

A small package (DESIGN.md 7):

* :mod:`~intersection_sim.bags.messages`: our message types (type store, .msg texts, hashes);
* :mod:`~intersection_sim.bags.writer`: :class:`BagWriter` and :func:`repair_bag`;
* :mod:`~intersection_sim.bags.reader`: :func:`read_bag` and :class:`BagContents`;
* :mod:`~intersection_sim.bags.info`: :func:`bag_info`, what ``ros2 bag info`` prints, and the
  recorded episodes;
* :mod:`~intersection_sim.bags.recovery`: the checked, streaming scan that salvages
  truncated or damaged MCAP files (chunk CRCs, framing, summary);
* :mod:`~intersection_sim.bags.errors`: :class:`BagError`, and :class:`BagWarning`, which is
  data on :attr:`BagContents.warnings` (what a bag read only in part lost), never a Python
  warning.
"""

from intersection_sim.bags.errors import BagError, BagWarning
from intersection_sim.bags.info import BagInfo, EpisodeInfo, TopicInfo, bag_info, format_bag_info
from intersection_sim.bags.messages import (
    OUR_TYPES,
    SEPARATOR,
    TOPIC_TYPES,
    MessageDefinitions,
    message_definitions,
)
from intersection_sim.bags.reader import (
    BagContents,
    BagMessage,
    read_bag,
    state_to_snapshot,
)
from intersection_sim.bags.recovery import MCAP_MAGIC
from intersection_sim.bags.writer import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_QOS,
    METADATA_VERSION,
    BagWriter,
    OfferedQos,
    Repaired,
    repair_bag,
)

__all__ = [
    'DEFAULT_CHUNK_SIZE', 'DEFAULT_QOS', 'MCAP_MAGIC', 'METADATA_VERSION', 'OUR_TYPES',
    'SEPARATOR', 'TOPIC_TYPES', 'BagContents', 'BagError', 'BagInfo', 'BagMessage',
    'BagWarning', 'BagWriter', 'EpisodeInfo', 'MessageDefinitions', 'OfferedQos', 'Repaired',
    'TopicInfo', 'bag_info', 'format_bag_info', 'message_definitions', 'read_bag',
    'repair_bag', 'state_to_snapshot',
]
