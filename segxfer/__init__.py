"""segxfer: grasp transfer between functional mesh segments.

The main entry points are importable from the package itself::

    import segxfer

    meshes = [segxfer.load_mesh(p) for p in ["21.off", "22.off", "23.off"]]
    result = segxfer.segment_category(meshes, seed=0)

* :func:`load_mesh`, :class:`Mesh`: reading and validating meshes
  (:mod:`segxfer.io`, :mod:`segxfer.mesh`);
* :func:`segment_category`: the joint segmentation of a category
  (:mod:`segxfer.segmentation`);
* :func:`cluster_segments`: clustering of segments (:mod:`segxfer.clustering`);
* :class:`Grasp`, :class:`GripperSpec`: the parallel-jaw grasp model
  (:mod:`segxfer.grasp`);
* :class:`GraspTransferer`: grasp transfer with provenance (:mod:`segxfer.transfer`);
* :func:`sample_antipodal_grasps`, :func:`grasp_robustness`, :func:`replan_grasp`:
  sampling, Dex-Net-style robustness and local re-planning;
* :func:`run_experiment`: the paper's experiment (:mod:`segxfer.experiment`);
* :func:`make_category`: synthetic categories (:mod:`segxfer.datasets.synthetic`);
* :class:`SegxferError` and its subclasses: the typed errors (:mod:`segxfer.errors`).

``__all__`` lists them all. Each is the object of its home module (where its
documentation is), imported on first use: ``import segxfer`` itself loads only the
errors, so importing one submodule (``segxfer.errors``, ``segxfer.io``) does not load
the others (scikit-learn, manifold3d, joblib, ...). The batch function
:func:`segxfer.robustness.robustness` is not exported: its name is that of its
module, and ``segxfer.robustness`` must stay the module.
"""

from __future__ import annotations

import importlib
from typing import Any

from segxfer import errors as _errors

__version__ = "0.1.0"

#: Exported name -> its home module, imported when the name is first used (the errors
#: module is already loaded: it is light, and its __all__ lists the error classes).
_LAZY: dict[str, str] = dict.fromkeys(_errors.__all__, "segxfer.errors") | {
    "SUPPORTED_FILE_TYPES": "segxfer.io",
    "load_mesh": "segxfer.io",
    "Mesh": "segxfer.mesh",
    "mesh_from_arrays": "segxfer.mesh",
    "CategorySegmentation": "segxfer.segmentation",
    "SegmentationParams": "segxfer.segmentation",
    "segment_category": "segxfer.segmentation",
    "segment_mesh_against": "segxfer.segmentation",
    "read_seg": "segxfer.segfile",
    "write_seg": "segxfer.segfile",
    "SegmentClusters": "segxfer.clustering",
    "cluster_segments": "segxfer.clustering",
    "Contact": "segxfer.grasp",
    "Grasp": "segxfer.grasp",
    "GraspError": "segxfer.grasp",
    "GripperSpec": "segxfer.grasp",
    "close_jaws": "segxfer.jaws",
    "AlignmentParams": "segxfer.alignment",
    "GraspTransferer": "segxfer.transfer",
    "TransferMesh": "segxfer.transfer",
    "TransferResult": "segxfer.transfer",
    "SamplerParams": "segxfer.sampling",
    "sample_antipodal_grasps": "segxfer.sampling",
    "RobustnessParams": "segxfer.robustness",
    "grasp_robustness": "segxfer.robustness",
    "ReplanParams": "segxfer.replan",
    "replan_grasp": "segxfer.replan",
    "physical_scale": "segxfer.scale",
    "ExperimentConfig": "segxfer.experiment",
    "run_experiment": "segxfer.experiment",
    "compare_segmentations": "segxfer.evaluate",
    "score_against_references": "segxfer.evaluate",
    "make_category": "segxfer.datasets.synthetic",
    "make_mesh": "segxfer.datasets.synthetic",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    """Import an exported name from its home module on first use (PEP 562)."""
    home = _LAZY.get(name)
    if home is None:
        raise AttributeError(f"module 'segxfer' has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # later uses skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
