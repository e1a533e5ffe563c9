"""The one place that reaches into the mcap library's ``Writer`` beyond its public API.

The writer's bulk path (:func:`gsc_replay.logs.writer._add_messages`) lays out a block of messages of one channel
in one array and hands it to the open chunk, as ``Writer.add_message`` would message by message (the same bytes,
a test checks): it needs the writer's open chunk builder, its statistics and its chunk-finishing step, which are
name-mangled private attributes. They are taken here only for the mcap releases the bulk path was checked
against (:data:`CHECKED_VERSIONS`, also the upper bound in pyproject.toml); on any other release, or where an
attribute is missing, :func:`writer_internals` returns None and the writer uses ``add_message`` for every
message: the same bytes, more slowly. ``tests/test_logs.py`` fails loudly on an mcap release outside the range.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import version
from typing import Any

from mcap.writer import Writer

CHECKED_VERSIONS = ((1, 2), (1, 6))
"""The first and last ``(major, minor)`` of the mcap releases whose ``Writer`` internals the bulk path matches."""


def mcap_version() -> tuple[int, int]:
    """The installed mcap release's ``(major, minor)``."""
    major, minor = version("mcap").split(".")[:2]
    return int(major), int("".join(ch for ch in minor if ch.isdigit()) or 0)


def supported() -> bool:
    """Whether the installed mcap release is one the bulk path was checked against."""
    lo, hi = CHECKED_VERSIONS
    return lo <= mcap_version() <= hi


@dataclass
class WriterInternals:
    """A ``Writer``'s open chunk builder, statistics and chunk-finishing step."""

    chunk_builder: Any
    """The open chunk (``None`` for an unchunked writer): ``count``, ``num_messages``, ``message_indices``,
    ``message_start_time``, ``message_end_time``, ``record_writer``."""
    statistics: Any
    """The summary's statistics record."""
    finish_chunk_if_full: Callable[[], None]
    """Finish (write) the chunk once it holds ``chunk_size`` bytes, as ``add_message`` does after each message."""


def writer_internals(w: Writer) -> WriterInternals | None:
    """The internals of ``w`` on a checked mcap release, or None (then use the public ``add_message``)."""
    if not supported():
        return None
    try:
        return WriterInternals(w._Writer__chunk_builder, w._Writer__statistics,  # type: ignore[attr-defined]
                               w._Writer__maybe_finalize_chunk)  # type: ignore[attr-defined]
    except AttributeError:
        return None
