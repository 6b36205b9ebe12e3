"""Shared fixtures for the segmentation-core tests (meshes from ``_meshes``)."""

from __future__ import annotations

import logging
import os

import pytest
from hypothesis import settings

from segxfer.dual_graph import build_dual_graph
from tests import _meshes

# Property tests draw the same examples on every machine and every run (no example
# database, a fixed derivation of examples from each test), so a fresh CI machine runs
# exactly what passed here; HYPOTHESIS_PROFILE=explore draws new random examples.
settings.register_profile("deterministic", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))

# Every app the tests start would collect and freeze the test process's whole heap
# (SEGXFER_GC_FREEZE, on by default for a served process): late in the suite that heap
# holds millions of objects and each API fixture's start took ~5 s of gc.collect().
# test_http_transport tests the freeze itself with the setting given explicitly.
os.environ.setdefault("SEGXFER_GC_FREEZE", "false")


@pytest.fixture(autouse=True)
def _library_loggers_restored():
    """Each test leaves the segxfer/segxferd loggers as it found them: ``segxfer serve``,
    ``worker`` and ``view`` invoked in-process (``CliRunner``) give them a stderr handler
    and stop their propagation, which would mix every later CLI test's INFO messages
    into its output and hide them from ``caplog``."""
    loggers = [logging.getLogger(name) for name in ("segxfer", "segxferd")]
    saved = [(lg.level, list(lg.handlers), lg.propagate) for lg in loggers]
    yield
    for lg, (level, handlers, propagate) in zip(loggers, saved, strict=True):
        lg.setLevel(level)
        lg.handlers[:] = handlers
        lg.propagate = propagate


@pytest.fixture(scope="session")
def stem_mesh():
    """(vertices, faces) of the stem-on-base solid, ~1600 faces."""
    return _meshes.stem_on_base(0.5)


@pytest.fixture(scope="session")
def stem_graph(stem_mesh):
    """Dual graph (alpha = 10) of :func:`stem_mesh`."""
    return build_dual_graph(*stem_mesh)


@pytest.fixture(scope="session")
def fine_stem_mesh():
    """(vertices, faces) of the stem-on-base solid subdivided finer, ~4000 faces."""
    return _meshes.stem_on_base(0.3)


@pytest.fixture(scope="session")
def fine_stem_graph(fine_stem_mesh):
    return build_dual_graph(*fine_stem_mesh)
