"""Id parameters of the routes (and page sizes): plain ASCII digits, checked before
the database.

One rule everywhere: an id is a positive integer written in ASCII digits (``+5``,
`` 1``, ``１`` or ``²`` are refused 422 naming the parameter). A path id that names
no row — including one beyond the column range ``1..MAX_ID``
(:mod:`segxferd.store.ids`) — is 404 like any other missing row; an id used as a
query filter is bounded by that range in the schema and refused 422 outside it.
"""

from __future__ import annotations

from typing import Annotated, Any

from annotated_types import Ge, Le
from pydantic import AfterValidator, BeforeValidator, WithJsonSchema

from segxferd.errors import (
    CategoryNotFoundError,
    ClusterNotFoundError,
    GraspNotFoundError,
    JobNotFoundError,
    LabelNotFoundError,
    MeshNotFoundError,
)
from segxferd.store.ids import MAX_ID, in_id_range, parse_id

__all__ = [
    "CategoryId",
    "ClusterId",
    "FilterId",
    "GraspId",
    "JobId",
    "LabelId",
    "MeshId",
    "PageSize",
]


def _digits(value: Any) -> Any:
    """A path or query string to its int (only ASCII digits); other inputs unchanged."""
    if isinstance(value, str):
        return parse_id(value)
    return value


def _existing(error: type[Exception]) -> AfterValidator:
    def check(value: int) -> int:
        if not in_id_range(value):
            raise error(value)  # no row can have it: the 404 of a missing row
        return value

    return AfterValidator(check)


def _path_id(error: type[Exception]) -> Any:
    return Annotated[
        int,
        BeforeValidator(_digits),
        Ge(1),
        _existing(error),
        WithJsonSchema({"type": "integer", "minimum": 1}),
    ]


CategoryId = _path_id(CategoryNotFoundError)
MeshId = _path_id(MeshNotFoundError)
GraspId = _path_id(GraspNotFoundError)
ClusterId = _path_id(ClusterNotFoundError)
LabelId = _path_id(LabelNotFoundError)
JobId = _path_id(JobNotFoundError)

#: An id as a query filter (``cluster=``, ``category=``): 422 outside ``1..MAX_ID``.
FilterId = Annotated[
    int,
    BeforeValidator(_digits),
    Ge(1),
    Le(MAX_ID),
    WithJsonSchema({"type": "integer", "minimum": 1, "maximum": MAX_ID}),
]

#: A page size (``limit=``): the ids' rule for how a count is written (``+5`` or
#: `` 5`` are 422 naming ``limit``), at least 1; each list caps it at its maximum.
PageSize = Annotated[
    int,
    BeforeValidator(_digits),
    Ge(1),
    WithJsonSchema({"type": "integer", "minimum": 1}),
]
