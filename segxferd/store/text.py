"""Plain text fields: names, labels, filters and file names the service stores or
compares with stored ones.

One rule on every backend: no control characters (Unicode category ``Cc``: NUL, tab,
newline, ...) and no lone surrogates (``Cs``, which JSON's ``\\ud800`` can carry and
UTF-8 cannot encode), and at most the column's length in characters. Postgres refuses
both at the driver (a 500 if it got there); SQLite stores them silently; so both are
refused before any query.
"""

from __future__ import annotations

import unicodedata
from typing import Annotated, Any

from pydantic import AfterValidator, Field

__all__ = ["check_plain", "plain_text", "text_problem"]

#: What the schema states of plain text (a client can check it; surrogates are not
#: expressible in a JSON Schema pattern and are refused all the same).
_NO_CONTROL = r"^[^\x00-\x1f\x7f-\x9f]*$"


def text_problem(value: str) -> str | None:
    """Why ``value`` is not plain text (the first control character or surrogate and
    its position), or None when it is."""
    for i, ch in enumerate(value):
        if unicodedata.category(ch) in ("Cc", "Cs"):
            return f"contains control character U+{ord(ch):04X} at position {i}"
    return None


def check_plain(value: str) -> str:
    """``value`` unchanged; ``ValueError`` naming the character unless plain text."""
    problem = text_problem(value)
    if problem is not None:
        raise ValueError(problem)
    return value


def plain_text(max_length: int, min_length: int = 1) -> Any:
    """A pydantic string type of ``min_length..max_length`` characters, plain text."""
    return Annotated[
        str,
        Field(
            min_length=min_length,
            max_length=max_length,
            json_schema_extra={"pattern": _NO_CONTROL},
        ),
        AfterValidator(check_plain),
    ]
