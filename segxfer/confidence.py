"""Transfer confidence: how likely a transferred grasp works (not in the paper).

A successful transfer only says that the jaws closed near the mapped line. Whether
the grasp *works* is re-checked on the target mesh afterwards: here, a transfer
works when its grasp is in force closure at its own contacts and keeps at least
half of the source grasp's robustness (:func:`works`). The confidence predicts that
from what is known when the transfer is made (:data:`FEATURES`, all in
:class:`segxfer.transfer.TransferResult`):

* ``lcp`` — the alignment's largest-common-point score;
* ``offset`` — how far the contacts moved from the mapped ones (source widths);
* ``log_width_ratio`` — ``|log(target width / source width)|``;
* ``cone_angle`` — the larger angle between a contact normal and the jaw axis;
* ``repaired`` — the mapped line failed and a nearby one was taken;
* ``fallback`` — a fallback transfer (nearest segment or whole mesh).

The model is a logistic regression on those features, standardized
(:meth:`ConfidenceModel.fit`, scikit-learn). :data:`DEFAULT` holds the one fitted
on the nine shared PSB categories by ``benchmarks/confidence.py``, which also
reports its calibration with each category left out of the fit and picks the
threshold: the lowest score above which the pooled left-out transfers worked at
least a target share of the time (90 % for the shipped one; 98 % is out of reach
with these features). The scores are calibrated — in every tenth of the score
range the share that worked is within 3 points of the mean score — but they do not
separate: what makes a transferred grasp lose its robustness is mostly not in the
transfer's fit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from segxfer.errors import ParameterError

__all__ = [
    "DEFAULT",
    "FEATURES",
    "ConfidenceModel",
    "calibration",
    "feature_matrix",
    "transfer_features",
    "works",
]

#: Columns of :func:`feature_matrix`.
FEATURES = ("lcp", "offset", "log_width_ratio", "cone_angle", "repaired", "fallback")


def feature_matrix(
    lcp: np.ndarray,
    offset: np.ndarray,
    width_ratio: np.ndarray,
    cone_angle: np.ndarray,
    repaired: np.ndarray,
    fallback: np.ndarray,
) -> np.ndarray:
    """(n, 6) float64 features (:data:`FEATURES`) from per-transfer values.

    Parameters
    ----------
    lcp, offset, width_ratio, cone_angle : (n,) float64
        As in :class:`segxfer.transfer.TransferResult` (successful transfers: finite).
    repaired, fallback : (n,) bool
    """
    cols = [
        np.asarray(x, dtype=np.float64).reshape(-1) for x in (lcp, offset, width_ratio, cone_angle)
    ]
    flags = [np.asarray(x, dtype=bool).reshape(-1).astype(np.float64) for x in (repaired, fallback)]
    n = {len(c) for c in cols + flags}
    if len(n) != 1:
        raise ParameterError(f"feature arrays differ in length: {sorted(n)}")
    lcp, offset, ratio, cone = cols
    if not all(np.isfinite(c).all() for c in cols):
        raise ParameterError(
            "features must be finite (confidence is for successful transfers only)"
        )
    if (ratio <= 0).any():
        raise ParameterError("width_ratio must be positive")
    return np.column_stack([lcp, offset, np.abs(np.log(ratio)), cone, *flags])


def transfer_features(results: Sequence) -> np.ndarray:
    """(n, 6) float64 features of successful :class:`~segxfer.transfer.TransferResult`."""
    bad = [i for i, r in enumerate(results) if not r.ok]
    if bad:
        raise ParameterError(
            f"results {bad[:5]} failed; confidence is for successful transfers only"
        )
    return feature_matrix(
        [r.lcp for r in results],
        [r.offset for r in results],
        [r.width_ratio for r in results],
        [r.cone_angle for r in results],
        [r.repaired for r in results],
        [r.fallback is not None for r in results],
    )


def works(force_closure: np.ndarray, r_transfer: np.ndarray, r_source: np.ndarray) -> np.ndarray:
    """(n,) bool: the re-check — force closure at the grasp's own contacts and
    ``r_transfer >= r_source / 2`` (robustness, :mod:`segxfer.robustness`)."""
    fc = np.asarray(force_closure, dtype=bool)
    return fc & (
        np.asarray(r_transfer, dtype=np.float64) >= 0.5 * np.asarray(r_source, dtype=np.float64)
    )


@dataclass(frozen=True)
class ConfidenceModel:
    """A fitted logistic confidence over :data:`FEATURES`.

    Attributes
    ----------
    coef : (6,) float64
        Weights of the standardized features.
    intercept : float
    mean, scale : (6,) float64
        Standardization of the features (``(x - mean) / scale``).
    threshold : float
        The default cut: transfers scoring at least this are "confident".
    """

    coef: tuple[float, ...]
    intercept: float
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    threshold: float = 0.5

    def __post_init__(self) -> None:
        k = len(FEATURES)
        for name in ("coef", "mean", "scale"):
            if len(getattr(self, name)) != k:
                raise ParameterError(
                    f"ConfidenceModel.{name} needs {k} values, got {len(getattr(self, name))}"
                )
        if not all(s > 0 for s in self.scale):
            raise ParameterError("ConfidenceModel.scale must be positive")
        if not 0.0 <= self.threshold <= 1.0:
            raise ParameterError(
                f"ConfidenceModel.threshold must lie in [0, 1], got {self.threshold!r}"
            )

    def score(self, features: np.ndarray) -> np.ndarray:
        """(n,) float64 in (0, 1): predicted probability that each transfer works.

        ``features`` is ``(n, 6) float64`` (:func:`feature_matrix`).
        """
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != len(FEATURES):
            raise ParameterError(f"features must have shape (n, {len(FEATURES)}), got {x.shape}")
        z = (x - np.asarray(self.mean)) / np.asarray(self.scale) @ np.asarray(
            self.coef
        ) + self.intercept
        return 1.0 / (1.0 + np.exp(-z))

    def score_results(self, results: Sequence) -> np.ndarray:
        """(n,) float64 scores of successful transfer results."""
        return self.score(transfer_features(results))

    @classmethod
    def fit(
        cls, features: np.ndarray, worked: np.ndarray, threshold: float = 0.5, C: float = 1.0
    ) -> ConfidenceModel:
        """Fit on ``features (n, 6) float64`` and ``worked (n,) bool`` (L2 logistic regression)."""
        from sklearn.linear_model import LogisticRegression

        x = np.asarray(features, dtype=np.float64)
        y = np.asarray(worked, dtype=bool)
        if x.ndim != 2 or x.shape != (len(y), len(FEATURES)):
            raise ParameterError(
                f"need features (n, {len(FEATURES)}) and worked (n,), got {x.shape} and {y.shape}"
            )
        if y.all() or not y.any():
            raise ParameterError("need transfers that worked and transfers that did not")
        mean = x.mean(axis=0)
        scale = x.std(axis=0)
        scale = np.where(scale > 1e-12, scale, 1.0)
        lr = LogisticRegression(C=C, max_iter=1000).fit((x - mean) / scale, y)
        return cls(
            tuple(float(c) for c in lr.coef_[0]),
            float(lr.intercept_[0]),
            tuple(float(m) for m in mean),
            tuple(float(s) for s in scale),
            threshold,
        )


def calibration(scores: np.ndarray, worked: np.ndarray, bins: int = 10) -> list[dict]:
    """Reliability table: per score bin ``[lo, hi)``, transfers, mean score, share that worked.

    ``scores (n,) float64`` in [0, 1], ``worked (n,) bool``.
    """
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(worked, dtype=bool)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, bins - 1)
    out = []
    for b in range(bins):
        sel = which == b
        out.append(
            {
                "lo": float(edges[b]),
                "hi": float(edges[b + 1]),
                "n": int(sel.sum()),
                "mean_score": float(s[sel].mean()) if sel.any() else None,
                "worked": float(y[sel].mean()) if sel.any() else None,
            }
        )
    return out


#: Fitted by ``python benchmarks/confidence.py RUN --target 0.9`` on the 93,573
#: successful transfers of ``segxfer experiment --categories cup,glasses,plier,
#: bearing,airplane,table,teddy,fish,fourleg --sources 5 --grasps 50 --seed 0
#: --replan`` (2026-12-17, BENCHMARKS.md). Its threshold is the lowest score above
#: which the left-out categories' transfers worked 90 % of the time (10 % of the
#: transfers score above it); no cut reaches 98 %: the best-scoring tenth works 90 %.
DEFAULT = ConfidenceModel(
    coef=(0.251588, 0.730107, -0.838135, -0.167281, -0.246606, -0.014554),
    intercept=1.141602,
    mean=(0.71672, 0.393962, 0.393238, 0.346379, 0.462516, 0.100659),
    scale=(0.178063, 1.144629, 0.43106, 0.094952, 0.498593, 0.300877),
    threshold=0.8918,
)
