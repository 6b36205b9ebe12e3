"""The paper's experiment end to end on two small synthetic categories."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from segxfer.cli import app
from segxfer.errors import ParameterError
from segxfer.experiment import (
    NOT_ATTEMPTED,
    ExperimentConfig,
    _diff_ci,
    coverage,
    report_markdown,
    summarize,
)

runner = CliRunner()
ARGS = [
    "experiment",
    "--synthetic",
    "mug,table",
    "--meshes",
    "3",
    "--sources",
    "2",
    "--grasps",
    "3",
    "--seed",
    "1",
    "--replan",
]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    res = runner.invoke(app, [*ARGS, "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out, res


def test_outputs_and_the_papers_columns(run):
    out, res = run
    for name in (
        "results.json",
        "report.md",
        "delta_r.png",
        "success.png",
        "categories/mug.json",
        "categories/table.json",
    ):
        assert (out / name).is_file(), name
    report = (out / "report.md").read_text()
    for col in (
        "attempts",
        "successes",
        "success rate",
        "without repair",
        "mean ΔR",
        "sd ΔR",
        "CI of difference",
        "mean ΔR re-planned",
    ):
        assert col in report
    data = json.loads((out / "results.json").read_text())
    recs = data["records"]
    assert {r["method"] for r in recs} == {"segment", "full"}
    assert {r["category"] for r in recs} == {"mug", "table"}
    # Baseline: every grasp to each of the other 2 meshes.
    full = [r for r in recs if r["method"] == "full" and r["category"] == "mug"]
    n_grasps = sum(data["categories"][0]["grasps_per_source"].values())
    assert len(full) == 2 * n_grasps
    for r in recs:
        if r["ok"]:
            assert 0 <= r["r_transfer"] <= 1 and 0 <= r["r_source"] <= 1
            assert r["delta_r"] == pytest.approx(r["r_transfer"] - r["r_source"])
            assert r["r_replanned"] >= 0
        else:
            assert r["reason"] and r["delta_r"] is None
    s = data["summary"]["all"]["segment"]
    assert s["attempts"] == sum(r["method"] == "segment" for r in recs)
    assert s["successes"] == sum(r["method"] == "segment" and r["ok"] for r in recs)
    assert s["successes_unrepaired"] == sum(
        r["method"] == "segment" and r["ok"] and not r["repaired"] for r in recs
    )
    assert "segment" in res.output and "full" in res.output
    # coverage: the headline column, and per category where it was lost
    assert "coverage" in report and "Where coverage is lost" in report
    for cat in ("mug", "table", "all"):
        for method in ("segment", "full"):
            cov = data["summary"][cat][method]["coverage"]
            n = sum(
                sum(c["grasps_per_source"].values()) * (len(c["meshes"]) - 1)
                for c in data["categories"]
                if cat in ("all", c["category"])
            )
            assert cov["pairs"] == n
            assert cov["covered"] + sum(cov["lost"].values()) == n
    # the baseline attempts every pair once: its coverage is its success rate
    full_all = data["summary"]["all"]["full"]
    assert full_all["coverage"]["covered"] == full_all["successes"]
    # the default fallback: every (grasp, other mesh) pair the segments did not serve got a
    # whole-mesh attempt, so the segment method left no pair unattempted
    seg_all = data["summary"]["all"]["segment"]
    assert "not_attempted" not in seg_all["coverage"]["lost"]
    assert seg_all["successes_fallback"] == sum(
        1 for r in recs if r["method"] == "segment" and r["ok"] and r["fallback"] == "full"
    )
    assert "of which fallback" in report


def test_resume_reuses_finished_categories_and_refuses_another_config(run):
    out, _ = run
    before = (out / "categories" / "mug.json").read_text()
    res = runner.invoke(app, [*ARGS, "--out", str(out), "--resume"])
    assert res.exit_code == 0, res.output
    assert (out / "categories" / "mug.json").read_text() == before
    other = [a if a != "1" else "2" for a in ARGS]  # another seed
    res = runner.invoke(app, [*other, "--out", str(out), "--resume"])
    assert res.exit_code == 1 and "another configuration" in res.output


def test_summary_statistics_and_ci():
    recs = [
        {"category": "c", "method": m, "ok": ok, "reason": None if ok else "too_wide", "delta_r": d}
        for m, ok, d in (
            ("segment", True, -0.1),
            ("segment", True, 0.1),
            ("segment", False, None),
            ("full", True, -0.3),
            ("full", True, -0.1),
        )
    ]
    s = summarize(recs, replan=False)
    assert s["c"]["segment"]["attempts"] == 3 and s["c"]["segment"]["successes"] == 2
    assert s["c"]["segment"]["delta_r"]["mean"] == pytest.approx(0.0)
    assert s["c"]["segment"]["failures"] == {"too_wide": 1}
    lo, hi = s["c"]["delta_r_difference_ci95"]
    assert lo < 0.2 < hi  # difference of means 0.2, symmetric interval
    assert (lo + hi) / 2 == pytest.approx(0.2)
    a = {"n": 1000, "mean": 0.0, "sd": 0.1}
    b = {"n": 1000, "mean": -0.05, "sd": 0.1}
    lo, hi = _diff_ci(a, b)
    assert lo > 0 and hi - lo == pytest.approx(2 * 1.96 * 0.1 * np.sqrt(2 / 1000), rel=0.01)


def test_coverage_counts_pairs_that_got_a_grasp_and_why_the_others_did_not():
    def rec(grasp, target, ok, reason=None, method="segment", closure=True):
        return {
            "category": "c",
            "method": method,
            "source": "a",
            "grasp": grasp,
            "target": target,
            "ok": ok,
            "reason": None if ok else reason,
            "delta_r": 0.0 if ok else None,
            "force_closure": closure if ok else None,
        }

    records = [
        rec(0, "b", False, "too_wide"),
        rec(0, "b", True, closure=False),  # a second segment worked
        rec(0, "c", False, "too_wide"),
        rec(0, "c", False, "too_wide"),
        rec(0, "c", False, "no_intersection"),
        rec(1, "b", False, "no_alignment"),  # nothing tried on c for grasp 1
        rec(1, "a", True),  # onto another segment of the source itself: not coverage
        rec(1, "c", True, method="full"),
    ]
    cats = [{"category": "c", "meshes": ["a", "b", "c"], "grasps_per_source": {"a": 2}}]
    seg = coverage(records, cats, "segment")
    assert seg == {
        "pairs": 4,
        "covered": 1,
        "coverage": 0.25,
        "covered_closure": 0,
        "coverage_closure": 0.0,
        "lost": {"too_wide": 1, "no_alignment": 1, NOT_ATTEMPTED: 1},
    }
    full = coverage(records, cats, "full")
    assert (full["covered"], full["covered_closure"], full["lost"]) == (1, 1, {NOT_ATTEMPTED: 3})
    summary = summarize(records, replan=False, categories=cats)
    assert summary["c"]["segment"]["coverage"] == seg == summary["all"]["segment"]["coverage"]
    assert summary["c"]["segment"]["success_rate"] == pytest.approx(2 / 7)
    assert "coverage" not in summarize(records, replan=False)["c"]["segment"]
    assert (
        coverage(
            [], [{"category": "x", "meshes": ["a"], "grasps_per_source": {"a": 3}}], "segment"
        )["coverage"]
        is None
    )


def test_config_is_validated():
    with pytest.raises(ParameterError, match="sources"):
        ExperimentConfig(sources=0)


def test_parallel_jobs_give_the_serial_records(run, tmp_path):
    # The module's run used --jobs 1; with two processes the alignments are prefetched,
    # and the transfers (by source) and re-planning (by target) fanned out.
    out, _ = run
    res = runner.invoke(app, [*ARGS, "--categories", "mug", "--out", str(tmp_path), "--jobs", "2"])
    assert res.exit_code == 0, res.output
    serial = json.loads((out / "categories" / "mug.json").read_text())["records"]
    parallel = json.loads((tmp_path / "categories" / "mug.json").read_text())["records"]
    assert sum(r["ok"] for r in serial) > 0 and all("r_replanned" in r for r in serial if r["ok"])

    def timeless(records):
        return [{k: v for k, v in r.items() if k != "seconds"} for r in records]

    assert timeless(parallel) == timeless(serial)


def test_a_fixed_scale_replaces_the_longest_extent(caplog):
    from segxfer.experiment import _scaled

    with pytest.raises(ParameterError, match="one of longest_extent and scale"):
        ExperimentConfig(scale=0.001)  # longest_extent is 0.15 by default
    with pytest.raises(ParameterError, match="scale must be a positive"):
        ExperimentConfig(longest_extent=None, scale=-1.0)
    config = ExperimentConfig(longest_extent=None, scale=0.001)
    assert config.as_dict()["scale"] == 0.001
    assert "scale" not in ExperimentConfig().as_dict()  # old runs keep their fingerprint
    box = np.array([[0, 0, 0], [120, 0, 0], [0, 80, 0], [0, 0, 90]], dtype=np.float64)
    scaled = _scaled(box, config, "mugs/a")
    np.testing.assert_allclose(np.ptp(scaled, axis=0), [0.12, 0.08, 0.09])
    assert not caplog.records
    _scaled(box * 100, config, "mugs/b")  # 12 m
    assert "mugs/b" in caplog.text and "over 1 m" in caplog.text


def test_on_segment_is_validated_fingerprinted_and_reported(run):
    with pytest.raises(ParameterError, match="on_segment"):
        ExperimentConfig(on_segment="both")
    with pytest.raises(ParameterError, match="on_segment"):
        ExperimentConfig(contacts="segment", repair=0, closure=False, on_segment="as_source")
    one, strict = ExperimentConfig(), ExperimentConfig(on_segment="as_source")
    # Runs from before the option keep their fingerprint; the strict rule gets its own.
    assert "on_segment" not in one.as_dict() and strict.as_dict()["on_segment"] == "as_source"
    assert one.fingerprint() != strict.fingerprint()
    out, _ = run
    summary = json.loads((out / "results.json").read_text())["summary"]
    assert "at least one contact on the target segment;" in report_markdown(summary, one, {})
    text = report_markdown(summary, strict, {})
    assert "both contacts on the target segment when the source grasp's two are" in text


def test_replan_successes_seeds_each_grasp_by_its_index_on_any_number_of_processes():
    from types import SimpleNamespace

    import trimesh

    from segxfer.experiment import _replan_successes, _seed
    from segxfer.replan import replan_grasp
    from segxfer.sampling import sample_antipodal_grasps
    from segxfer.transfer import TransferMesh

    boxes = {
        name: trimesh.creation.box(extents=ext)
        for name, ext in (("a", (0.04, 0.05, 0.08)), ("b", (0.05, 0.03, 0.06)))
    }
    meshes = {  # two segments each: the faces on either side of z = 0
        k: TransferMesh(m.vertices, m.faces, (m.triangles_center[:, 2] > 0).astype(np.int64))
        for k, m in boxes.items()
    }
    config = ExperimentConfig(seed=3, replan=True)
    results = []
    for name in ("a", "b", "a"):
        g = sample_antipodal_grasps(boxes[name], 2, config.gripper, seed=len(results)).grasps
        results += [
            (None, 0, SimpleNamespace(ok=True, target_mesh=name, target_segment=None, grasp=x))
            for x in g
        ]
        results.append((None, 0, SimpleNamespace(ok=False, target_mesh=name)))
    results[0][2].target_segment = 1
    expected = np.full(len(results), np.nan)
    for j, (_, _, res) in enumerate(results):
        if res.ok:
            m = meshes[res.target_mesh]
            seg = 1 if j == 0 else int(m.labels[res.grasp.c1.face])
            expected[j] = replan_grasp(
                boxes[res.target_mesh],
                res.grasp,
                config.gripper,
                m.segment_faces(seg),
                config.replanning,
                config.robustness,
                seed=_seed(config, "c", "segment", "replan", j),
            ).robustness_after
    assert np.isnan(expected).sum() == 3 and np.isfinite(expected).sum() >= 6
    for jobs in (1, 2):
        cfg = ExperimentConfig(seed=3, replan=True, jobs=jobs)
        got = _replan_successes("c", "segment", results, meshes, cfg)
        np.testing.assert_array_equal(got, expected)
