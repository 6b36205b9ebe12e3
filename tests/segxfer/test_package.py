"""The package's own namespace: ``segxfer.__all__`` and its lazy imports."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import segxfer
import segxfer.errors

#: Entry points the README names; each must be in segxfer.__all__.
README_NAMES = (
    "load_mesh Mesh mesh_from_arrays segment_category segment_mesh_against SegmentationParams "
    "write_seg read_seg cluster_segments Grasp GripperSpec close_jaws GraspTransferer "
    "sample_antipodal_grasps grasp_robustness replan_grasp physical_scale run_experiment "
    "make_category SegxferError MeshError ParameterError"
).split()
EXPORTS = sorted(set(segxfer.__all__) - {"__version__"})


def test_all_names_the_readme_entry_points_once():
    assert len(segxfer.__all__) == len(set(segxfer.__all__))
    assert set(README_NAMES) <= set(segxfer.__all__)
    assert set(segxfer.errors.__all__) <= set(segxfer.__all__)


@pytest.mark.parametrize("name", EXPORTS)
def test_every_export_is_the_object_of_its_home_module(name):
    namespace: dict = {}
    exec(f"from segxfer import {name}", namespace)
    value = namespace[name]
    assert getattr(segxfer, name) is value
    assert name in dir(segxfer)
    # The home module: where a class or function is defined, else the one segxfer names.
    home = getattr(value, "__module__", None) or segxfer._LAZY[name]
    module = importlib.import_module(home)
    assert getattr(module, name) is value
    assert name in module.__all__


def test_star_import_gives_every_name():
    namespace: dict = {}
    exec("from segxfer import *", namespace)
    assert set(segxfer.__all__) <= set(namespace)


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'load_meshes'"):
        segxfer.load_meshes  # noqa: B018


def test_submodule_names_stay_modules():
    import segxfer.robustness

    assert segxfer.robustness.__name__ == "segxfer.robustness"
    assert segxfer.robustness.robustness.__module__ == "segxfer.robustness"


def test_import_segxfer_loads_only_the_errors():
    code = (
        "import sys, segxfer; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('segxfer', 'numpy', 'scipy', 'sklearn', 'trimesh')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["['segxfer',", "'segxfer.errors']"]


def test_the_library_never_imports_the_service():
    # The layering: segxfer imports none of segxferd (nor the service's database and
    # HTTP stack), and so neither do its tests in tests/segxfer.
    import ast
    from pathlib import Path

    forbidden = {"segxferd", "sqlalchemy", "fastapi", "alembic", "psycopg", "uvicorn"}
    root = Path(__file__).resolve().parents[2]
    files = sorted((root / "segxfer").rglob("*.py")) + sorted(Path(__file__).parent.glob("*.py"))
    offenders = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            offenders += [
                f"{path.relative_to(root)}: {n}" for n in names if n.split(".")[0] in forbidden
            ]
    assert len(files) > 40 and offenders == []
