"""The candidates of the 20 PSB cups are what they were before the compiled merge loop.

The digests below were recorded with the pure-Python agglomeration (commit 5c1b89a,
before ``segxfer._agglomerate`` existed); both backends must reproduce them, bit for
bit: hierarchical labels, refined labels and the membership of every candidate.
Skipped without the PSB data (``SEGXFER_PSB_DIR``).
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest

from segxfer import hierarchical
from segxfer.candidates import generate_candidates
from segxfer.datasets import psb
from segxfer.dual_graph import build_dual_graph
from segxfer.io import load_mesh

#: model id -> sha256[:16] of (initial_labels int64, base_labels int64, membership bool),
#: generate_candidates(k=10, beta=0.25, alpha=10) as before the compiled loop.
CUP_DIGESTS = {
    21: ("8995cfcd3437d60d", "0be7e3dee0391f2c", "70268a6df1448cbc"),
    22: ("f5223eea7d1dd487", "0e582f730c806318", "58f11ef3270c18bf"),
    23: ("ba7ad6c27446f761", "db92dc9243ec7dd5", "d845bcc1fdf42e7a"),
    24: ("c9446d7eda622d2c", "354b33d00d1a77a0", "4b315ee4b451e772"),
    25: ("4b2d6b175c1a3aa4", "4193aa35886e67a2", "fab6d253850f41d1"),
    26: ("4a7534fc4a0ea15d", "7d4dbdf21b09fd1a", "bef45f09ee83c224"),
    27: ("7d1a40a5d5422c41", "f536f7e43996c3ec", "fb07202272e17398"),
    28: ("37320296f78081c7", "f89c9a78be5230f5", "118c48e5232b3c3e"),
    29: ("835329417268c43e", "7b207dffd44cd6d7", "d58d3f4cb5c385c5"),
    30: ("97f17362d4164fab", "64044b68601b3d61", "19443812a7110a0b"),
    31: ("a04500506999caf2", "c80e08ec5d04961c", "bb83c7137adb345d"),
    32: ("4ea23abbcd475d65", "6858d99352de2b2c", "26fb81efa0cc45fe"),
    33: ("e7c367387ccf101f", "c5f1d8f33e48f2d4", "e49fd46ee0848eeb"),
    34: ("8a8e800632b073d4", "e4abc68937367b22", "98ab90bd633ea722"),
    35: ("40852535a9049771", "1e46006c0531cecc", "85383d37ad5f06b6"),
    36: ("217409285c929945", "e4e570d1cab80e31", "fd67d16184c2bfca"),
    37: ("3446150ce5a2eb02", "6e57d15f017ee29e", "889fd0fcd5f31161"),
    38: ("db26dd1cce23cab0", "587746e326f0d186", "dcbb1f284b5a0293"),
    39: ("67037f13451ecbe1", "e54a42cbe020305e", "a6cd6dc2c3dde96b"),
    40: ("ad66d4bb0843c31a", "8a0935d962f6f371", "2109380adc5726f5"),
}

BACKENDS = [
    "python",
    pytest.param(
        "compiled",
        marks=pytest.mark.skipif(
            not hierarchical.compiled_available(), reason="segxfer._agglomerate is not built"
        ),
    ),
]


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


@pytest.fixture(scope="module")
def cup_graphs():
    root = psb.find_psb_root()
    if root is None:
        tried = os.environ.get(psb.PSB_ENV_VAR, "").strip() or psb._default_root()
        pytest.skip(f"PSB data not found at {tried}: set {psb.PSB_ENV_VAR}")
    models = psb.list_models(root, "cup")
    if [m.model_id for m in models] != list(CUP_DIGESTS):
        pytest.skip(f"PSB data at {root} does not hold the 20 cups 21-40")
    meshes = {m.model_id: load_mesh(m.mesh_path) for m in models}
    return {i: build_dual_graph(mesh.vertices, mesh.faces) for i, mesh in meshes.items()}


@pytest.mark.psb
@pytest.mark.parametrize("backend", BACKENDS)
def test_cup_candidates_are_unchanged(cup_graphs, backend):
    changed = []
    for model_id, graph in cup_graphs.items():
        cands = generate_candidates(
            graph, np.random.default_rng(0), d2_samples=200, d2_bins=8, backend=backend
        )
        got = (
            _digest(cands.initial_labels.astype(np.int64)),
            _digest(cands.base_labels.astype(np.int64)),
            _digest(cands.membership.astype(np.bool_)),
        )
        if got != CUP_DIGESTS[model_id]:
            changed.append(model_id)
    assert changed == []
