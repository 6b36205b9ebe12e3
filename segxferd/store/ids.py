"""The range of a row id: every ``id`` column is ``INTEGER`` (32-bit signed on
Postgres), so the service accepts ids in ``1..MAX_ID`` on every backend alike.

An id outside that range names no row; it never reaches the database (SQLite would
overflow past 2^63 - 1, Postgres past 2^31 - 1, each with its own error).
"""

from __future__ import annotations

__all__ = ["MAX_ID", "in_id_range", "parse_id"]

#: The largest id of an ``INTEGER`` primary key on Postgres (2^31 - 1).
MAX_ID = 2**31 - 1

#: Longest decimal id text accepted at all (longer is refused, not converted).
MAX_ID_DIGITS = 64


def in_id_range(value: int) -> bool:
    """Whether ``value`` can be the id of a row (``1 <= value <= MAX_ID``)."""
    return 1 <= value <= MAX_ID


def parse_id(text: str) -> int:
    """The integer of an id written as plain ASCII decimal digits.

    Raises ``ValueError`` naming the reason for anything else: signs, spaces,
    underscores, non-ASCII digits (``"１"``, ``"²"``), or more than
    :data:`MAX_ID_DIGITS` digits. The value itself is not range-checked.
    """
    if not text:
        raise ValueError("must be a positive integer, got an empty string")
    if not (text.isascii() and text.isdigit()):
        raise ValueError("must be a positive integer written in ASCII digits 0-9 only")
    if len(text) > MAX_ID_DIGITS:
        raise ValueError(f"must be a positive integer of at most {MAX_ID_DIGITS} digits")
    return int(text)
