"""Which binary labels are wrong, judged by the model's own confidence on each label stream (pure).

In the spirit of confident learning (Northcutt et al., 2021) nothing is a fixed threshold: for one
label stream (one LED, or "peer in view") the model's scores on the samples labelled 0 and on those
labelled 1 tell what "the model sees a 0" and "the model sees a 1" look like, and how many labels
disagree with what the model sees. Here those are modelled, not just averaged: each true class
gives a Gaussian of the score (a logit), the labels are flipped at a rate per given label, and EM
fits both from the noisy labels. A label's score is then the posterior probability that it is
wrong. (Confident learning's mean-confidence thresholds sit in the middle of each class, so they
pass only about half the wrong labels of a model whose scores spread evenly; the posterior puts
the boundary between the classes, where the densities say it is.)

Samples may come in units that share one label (the frames under one LED message): a unit's score
is the mean of its samples', with the spread that n samples of it have, so that a message seen in
eight frames counts as eight looks at one label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LabelNoise:
    """The fit of one binary label stream, per unit (in sorted unit order)."""

    units: np.ndarray  # (U,) unit ids
    labels: np.ndarray  # (U,) given label of each unit
    score: np.ndarray  # (U,) mean score of the unit's samples
    count: np.ndarray  # (U,) samples per unit
    p_wrong: np.ndarray  # (U,) posterior probability that the unit's label is wrong
    mean: tuple[float, float]  # score mean of true class 0 and 1
    spread: tuple[float, float]  # score std of a one-sample unit of true class 0 and 1
    flip_rate: tuple[float, float]  # P(wrong | given 0), P(wrong | given 1)
    separation: float  # (mean_1 - mean_0) / pooled spread: how well the model tells the classes

    def judged_wrong(self, min_posterior: float = 0.5) -> np.ndarray:
        """(U,) bool: the units whose label is wrong with probability at least `min_posterior`
        (0.5: more likely wrong than right)."""
        return self.p_wrong >= min_posterior

    @property
    def flagged(self) -> np.ndarray:
        return self.judged_wrong()

    @property
    def expected_errors(self) -> float:
        return float(self.p_wrong.sum())


def logit(p: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    q = np.clip(np.asarray(p, np.float64), eps, 1.0 - eps)
    return np.log(q / (1.0 - q))


def label_error_posterior(
    labels: np.ndarray,
    scores: np.ndarray,
    units: np.ndarray | None = None,
    *,
    prior: float = 0.05,
    prior_units: float = 20.0,
    min_per_class: int = 5,
    iterations: int = 100,
) -> LabelNoise | None:
    """Fit the two-class model to per-sample (label, score); None when it cannot be fitted.

    `units` groups samples that share one label (ids; every sample its own unit when None).
    It cannot be fitted with fewer than `min_per_class` units of a label, or when the model's
    scores are not higher for label 1 than for label 0 (it does not see this label at all).
    """
    y = np.asarray(labels).astype(np.int64)
    z = np.asarray(scores, np.float64)
    if y.shape != z.shape or y.ndim != 1:
        raise ValueError(f"labels {y.shape} and scores {z.shape} must be equal 1-D shapes")
    ids = np.arange(len(y)) if units is None else np.asarray(units)
    uniq, inverse, count = np.unique(ids, return_inverse=True, return_counts=True)
    if not len(uniq):
        return None
    mean = np.bincount(inverse, z) / count
    label = np.zeros(len(uniq), np.int64)
    label[inverse] = y
    if np.bincount(inverse, y != label[inverse]).any():
        raise ValueError("every sample of a unit must carry the unit's label")
    if min(int((label == 0).sum()), int((label == 1).sum())) < min_per_class:
        return None
    within = np.bincount(inverse, (z - mean[inverse]) ** 2)  # sum of squares per unit

    # Start from robust per-label estimates (median, MAD): a plain mean and variance over the
    # labels as given would stretch each class over its wrong labels, and EM would keep them.
    mu, tau2, s2, rho = np.zeros(2), np.ones(2), np.zeros(2), np.full(2, prior)
    for c in (0, 1):
        given = label == c
        mu[c] = np.median(mean[given])
        dof = np.sum(count[given] - 1)
        s2[c] = np.sum(within[given]) / dof if dof > 0 else 0.0
        mad = 1.4826 * np.median(np.abs(mean[given] - mu[c]))
        tau2[c] = max(mad**2 - s2[c] / np.median(count[given]), 1e-4)
    if mu[1] <= mu[0]:
        return None
    r = _posterior_right(label, mean, count, mu, tau2, s2, rho)  # P(label right) per unit
    for _ in range(iterations):
        for c in (0, 1):
            w = np.where(label == c, r, 1.0 - r)  # P(true class = c)
            mu[c] = np.sum(w * mean) / max(w.sum(), 1e-12)
            dof = np.sum(w * (count - 1))
            s2[c] = np.sum(w * within) / dof if dof > 0 else 0.0
            excess = (mean - mu[c]) ** 2 - s2[c] / count
            tau2[c] = max(np.sum(w * excess) / max(w.sum(), 1e-12), 1e-4)
        for c in (0, 1):
            given = label == c
            # The flip rate's posterior mean under a Beta prior worth `prior_units` units at
            # `prior`: the plain mean can collapse toward 0 (few units flagged -> a lower rate ->
            # still fewer flagged), and then no label of that class is ever judged wrong.
            wrong = float(np.sum(1.0 - r[given]))
            rho[c] = min(0.5, (wrong + prior_units * prior) / (int(given.sum()) + prior_units))
        if mu[1] <= mu[0]:
            return None
        r_new = _posterior_right(label, mean, count, mu, tau2, s2, rho)
        if np.max(np.abs(r_new - r)) < 1e-7:
            r = r_new
            break
        r = r_new
    spread = np.sqrt(tau2 + s2)
    return LabelNoise(
        units=uniq,
        labels=label,
        score=mean,
        count=count,
        p_wrong=1.0 - r,
        mean=(float(mu[0]), float(mu[1])),
        spread=(float(spread[0]), float(spread[1])),
        flip_rate=(float(rho[0]), float(rho[1])),
        separation=float((mu[1] - mu[0]) / np.sqrt(np.mean(spread**2))),
    )


def _posterior_right(
    label: np.ndarray,
    mean: np.ndarray,
    count: np.ndarray,
    mu: np.ndarray,
    tau2: np.ndarray,
    s2: np.ndarray,
    rho: np.ndarray,
) -> np.ndarray:
    """P(label right | unit mean score) under the fitted model."""
    log_like = np.zeros((len(mean), 2))
    for c in (0, 1):
        var = tau2[c] + s2[c] / count
        log_like[:, c] = -0.5 * (mean - mu[c]) ** 2 / var - 0.5 * np.log(var)
    same = log_like[np.arange(len(mean)), label] + np.log(1.0 - rho[label])
    other = log_like[np.arange(len(mean)), 1 - label] + np.log(np.maximum(rho[label], 1e-12))
    return 1.0 / (1.0 + np.exp(np.clip(other - same, -50, 50)))


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of `scores` for `labels` (ties count half); NaN with one class."""
    s = np.asarray(scores, np.float64)
    y = np.asarray(labels).astype(bool)
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    # Average ranks over ties (1-based), as the Mann-Whitney U statistic needs.
    _, first, counts = np.unique(s[order], return_index=True, return_counts=True)
    ranks[order] = np.repeat(first + (counts + 1) / 2.0, counts)
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))
