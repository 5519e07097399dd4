"""The errors and warnings of bag I/O.

A :class:`BagError` stops a read or a write; a :class:`BagWarning` is data: :func:`read_bag`
returns it on :attr:`BagContents.warnings` (a bag read only in part) and every caller shows it
(bag_eval prints it, trainer_node logs it, BagTrainer keeps it in its report).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


def one_line(text: str) -> str:
    """Collapse ``text`` (an exception's message may span lines: YAML's do) to one line."""
    return ' '.join(str(text).split())


class BagError(RuntimeError):
    """A bag that cannot be written or read; the text names the problem and the fix.

    The text is always one line (what a tool prints as its one ``error:`` line, what
    trainer_node logs), whatever the exceptions quoted in it spanned.
    """

    def __init__(self, message: str) -> None:
        """Keep ``message`` on one line."""
        super().__init__(one_line(message))


@dataclass(frozen=True)
class BagWarning:
    """A bag was read only in part (truncated) or without its metadata.yaml.

    Attributes:
        path: the bag directory or .mcap file.
        message: what was read and what was lost, and how to keep a clean copy.
    """

    path: Path
    message: str

    def __post_init__(self) -> None:
        """Keep the message on one line."""
        object.__setattr__(self, 'message', one_line(self.message))

    def __str__(self) -> str:
        """``<path>: <message>``, the text shown to the user."""
        return f'{self.path}: {self.message}'
