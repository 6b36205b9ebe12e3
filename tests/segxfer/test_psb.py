"""Tests of segxfer.datasets.psb: the benchmark's layout on disk."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from segxfer.datasets import psb
from segxfer.datasets.psb import (
    PSB_CATEGORIES,
    PSB_ENV_VAR,
    PSBModel,
    find_psb_root,
    list_models,
    load_human_segmentations,
)
from segxfer.errors import ParameterError, SegFileError
from segxfer.evaluate import human_consistency
from segxfer.segfile import write_seg


def _write_off(path: Path, mesh: trimesh.Trimesh) -> None:
    lines = ["OFF", f"{len(mesh.vertices)} {len(mesh.faces)} 0"]
    lines += [" ".join(f"{c:.6f}" for c in v) for v in mesh.vertices]
    lines += ["3 " + " ".join(str(i) for i in f) for f in mesh.faces]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def fake_psb(tmp_path):
    """A tiny PSB layout: cup models 21 and 23 (22 absent), 12-face boxes."""
    root = tmp_path / "psb"
    (root / "off").mkdir(parents=True)
    box = trimesh.creation.box()
    n = len(box.faces)
    for model_id, ks in [(21, [0, 1, 2, 10]), (23, [0, 1])]:
        _write_off(root / "off" / f"{model_id}.off", box)
        seg_dir = root / "seg" / "Benchmark" / str(model_id)
        seg_dir.mkdir(parents=True)
        for k in ks:
            labels = (np.arange(n) * (k + 1)) % 3
            write_seg(seg_dir / f"{model_id}_{k}.seg", labels)
        (seg_dir / "README").write_text("not a segmentation\n")
    # A model of another category must not show up in "cup".
    _write_off(root / "off" / "41.off", box)
    return root


def test_categories_cover_the_benchmark():
    assert len(PSB_CATEGORIES) == 19
    ids = [i for r in PSB_CATEGORIES.values() for i in r]
    assert len(ids) == 380 == len(set(ids))
    assert min(ids) == 1 and max(ids) == 400
    assert not set(range(261, 281)) & set(ids)
    assert "spring" not in PSB_CATEGORIES
    assert list(PSB_CATEGORIES["cup"]) == list(range(21, 41))
    assert PSB_CATEGORIES["bearing"] == range(341, 361)
    assert PSB_CATEGORIES["fourleg"] == range(381, 401)


def test_list_models_finds_present_models_sorted(fake_psb):
    models = list_models(fake_psb, "cup")
    assert [m.model_id for m in models] == [21, 23]
    first = models[0]
    assert isinstance(first, PSBModel)
    assert first.category == "cup"
    assert first.mesh_path == fake_psb / "off" / "21.off"
    assert [p.name for p in first.seg_paths] == ["21_0.seg", "21_1.seg", "21_2.seg", "21_10.seg"]
    assert list_models(fake_psb, "plier") == []
    assert [m.model_id for m in list_models(fake_psb, "glasses")] == [41]
    assert list_models(fake_psb, "glasses")[0].seg_paths == []


def test_list_models_unknown_category_lists_known_ones(fake_psb):
    with pytest.raises(ParameterError) as info:
        list_models(fake_psb, "teapot")
    assert "teapot" in str(info.value)
    assert "cup" in str(info.value) and "fourleg" in str(info.value)


def test_list_models_rejects_a_non_psb_root(tmp_path):
    with pytest.raises(ParameterError, match="off/"):
        list_models(tmp_path, "cup")


def test_load_human_segmentations(fake_psb):
    model = list_models(fake_psb, "cup")[0]
    mesh = trimesh.load(model.mesh_path, process=False)
    segs = load_human_segmentations(model, len(mesh.faces))
    assert len(segs) == 4
    n = len(mesh.faces)
    for seg, k in zip(segs, [0, 1, 2, 10], strict=True):
        assert seg.dtype == np.int64 and seg.shape == (n,)
        np.testing.assert_array_equal(seg, (np.arange(n) * (k + 1)) % 3)
    with pytest.raises(SegFileError, match="faces"):
        load_human_segmentations(model, n + 1)


def test_find_psb_root_explicit_env_and_default(fake_psb, tmp_path, monkeypatch):
    monkeypatch.delenv(PSB_ENV_VAR, raising=False)
    assert find_psb_root(fake_psb) == fake_psb
    assert find_psb_root(str(fake_psb)) == fake_psb
    assert find_psb_root(tmp_path / "nowhere") is None

    monkeypatch.setenv(PSB_ENV_VAR, str(fake_psb))
    assert find_psb_root() == fake_psb
    # An explicit argument wins over the environment variable.
    assert find_psb_root(tmp_path / "nowhere") is None

    not_psb = tmp_path / "empty"
    not_psb.mkdir()
    monkeypatch.setenv(PSB_ENV_VAR, str(not_psb))
    assert find_psb_root() is None

    monkeypatch.delenv(PSB_ENV_VAR)
    monkeypatch.setattr(psb, "_default_root", lambda: fake_psb)
    assert find_psb_root() == fake_psb
    monkeypatch.setattr(psb, "_default_root", lambda: not_psb)
    assert find_psb_root() is None


def test_default_root_is_next_to_the_repository():
    repo_root = Path(psb.__file__).resolve().parents[2]
    assert (repo_root / "segxfer").is_dir()
    assert psb._default_root() == repo_root.parent / "shared" / "data" / "psb"


@pytest.mark.psb
def test_real_cup_human_consistency():
    root = find_psb_root()
    if root is None:
        tried = os.environ.get(PSB_ENV_VAR, "").strip() or psb._default_root()
        pytest.skip(f"PSB data not found at {tried}: set {PSB_ENV_VAR}")
    models = list_models(root, "cup")
    if not models:
        pytest.skip(f"PSB data at {root} has no cup model: set {PSB_ENV_VAR}")
    model = models[0]
    mesh = trimesh.load(model.mesh_path, process=False)
    segs = load_human_segmentations(model, len(mesh.faces))
    assert len(segs) >= 2
    scores = human_consistency(
        np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64), segs
    )
    assert 0.0 < scores.rand_index_error < 0.4
    assert 0.0 <= scores.hamming < 0.5
    assert scores.hamming_rm == pytest.approx(scores.hamming_rf)
    assert 0.0 <= scores.gce < 0.5
    assert 0.0 <= scores.lce <= scores.gce + 1e-12
    assert 0.0 < scores.cut_discrepancy < 2.0
