"""KLD / SIM / NSS by hand on tiny maps (docs/evaluation.md definitions)."""

import math

import numpy as np

from sea import metrics


def test_identical_maps():
    g = np.array([[0.0, 1.0], [0.0, 1.0]])
    assert abs(metrics.kld(g, g)) < 1e-9
    assert abs(metrics.sim(g, g) - 1.0) < 1e-9


def test_hand_computed_case():
    pred = np.array([[1.0, 3.0]])
    gt = np.array([[1.0, 1.0]])
    p, g = np.array([0.25, 0.75]), np.array([0.5, 0.5])
    want_kld = sum(gi * math.log(gi / (pi + 1e-12) + 1e-12) for gi, pi in zip(g, p))
    assert abs(metrics.kld(pred, gt) - want_kld) < 1e-12
    assert abs(metrics.sim(pred, gt) - 0.75) < 1e-12
    # NSS: s = [-1, 1]; f = (gt - 1) / (0 + eps) = [0, 0] → F = [0, 0] → 0 / (2 * 1e-12).
    assert metrics.nss(pred, gt) == 0.0
    gt2 = np.array([[0.0, 1.0]])
    assert abs(metrics.nss(pred, gt2) - 1.0 / (1 + 2e-12)) < 1e-9


def test_constant_prediction():
    pred = np.full((4, 4), 0.5)
    gt = np.zeros((4, 4))
    gt[0, 0] = 1.0
    assert metrics.nss(pred, gt) == 0.0  # documented: z-scores of a constant map are 0
    assert abs(metrics.sim(pred, gt) - 1 / 16) < 1e-12
    assert abs(metrics.kld(pred, gt) - math.log(16)) < 1e-6


def test_centre_gaussian_peaks_in_the_middle():
    c = metrics.centre_gaussian(224)
    assert c.shape == (224, 224) and c.max() <= 1.0 and c[112, 112] > 0.99 and c[0, 0] < 0.05
