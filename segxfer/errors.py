"""Typed errors raised by segxfer.

Every error names its source (a file path or a caller-given name) and the reason,
so a user segmenting a folder of meshes can tell which file failed and why.
"""

from __future__ import annotations

__all__ = [
    "MeshError",
    "MeshFormatError",
    "MeshGeometryError",
    "MeshTopologyError",
    "ParameterError",
    "SegFileError",
    "SegxferError",
]


class SegxferError(Exception):
    """Base class of every error segxfer raises on purpose."""


class MeshError(SegxferError):
    """A mesh could not be loaded or failed validation.

    Parameters
    ----------
    source : str
        The file path or name the mesh came from.
    reason : str
        What is wrong, in words a user can act on.
    """

    def __init__(self, source: str, reason: str):
        self.source = str(source)
        self.reason = reason
        super().__init__(f"{self.source}: {reason}")


class MeshFormatError(MeshError):
    """The bytes could not be parsed in the declared or detected format."""


class MeshGeometryError(MeshError):
    """The mesh parsed but its geometry is unusable (non-finite, too small, no area)."""


class MeshTopologyError(MeshError):
    """The mesh is not a single edge-connected triangle surface."""


class SegFileError(SegxferError):
    """A PSB ``.seg`` file is malformed or does not match its mesh."""

    def __init__(self, source: str, reason: str):
        self.source = str(source)
        self.reason = reason
        super().__init__(f"{self.source}: {reason}")


class ParameterError(SegxferError, ValueError):
    """A parameter is out of its valid range; the message names it."""
