import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from model.evaluation.pose_errors import AUC_THRESHOLDS, add, adds, auc, pose_error, rank_correlation, recall


def test_add_by_hand():
    pts = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0]])
    R_e = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    # Points move to (0,0,0), (0,1,0), (−2,0,0): distances 0, √2, √8.
    expected = (0 + np.sqrt(2) + np.sqrt(8)) / 3
    assert add(R_e, np.zeros(3), np.eye(3), np.zeros(3), pts) == pytest.approx(expected)
    assert add(np.eye(3), np.array([0, 0, 3.0]), np.eye(3), np.zeros(3), pts) == pytest.approx(3.0)


def test_adds_by_hand_is_zero_under_a_symmetry_and_not_add():
    # A square in the xy plane is symmetric under a 90° turn about z.
    pts = np.array([[1.0, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]])
    R_e = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    assert adds(R_e, np.zeros(3), np.eye(3), np.zeros(3), pts) == pytest.approx(0.0, abs=1e-12)
    assert add(R_e, np.zeros(3), np.eye(3), np.zeros(3), pts) == pytest.approx(2.0)
    # Shifted by 0.5 along x: nearest neighbours are 0.5 away.
    assert adds(np.eye(3), np.array([0.5, 0, 0]), np.eye(3), np.zeros(3), pts) == pytest.approx(0.5)
    assert pose_error(R_e, np.zeros(3), np.eye(3), np.zeros(3), pts, symmetric=True) == pytest.approx(0.0, abs=1e-12)


def test_recall_is_strict_and_auc_uses_44_thresholds():
    assert len(AUC_THRESHOLDS) == 44 and AUC_THRESHOLDS[20] == 0.1
    errors = np.array([0.0, 0.05, 0.1, 0.3])
    assert recall(errors, 0.1) == 0.5  # 0.1 itself is not below 0.1
    # error 0 counts at every threshold but the first (0 < 0 is false): 43/44.
    assert auc(np.array([0.0])) == pytest.approx(43 / 44)
    assert auc(np.array([1.0])) == 0.0


def test_rank_correlation():
    errors = np.array([0.1, 0.5, 0.2, 0.9])
    assert rank_correlation(errors * 3, errors) == pytest.approx((1.0, 1.0))
    assert rank_correlation(-errors, errors) == pytest.approx((-1.0, -1.0))
    assert np.isnan(rank_correlation(np.ones(4), errors)[0])
