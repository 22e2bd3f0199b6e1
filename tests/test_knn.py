import numpy as np
import pytest
from sklearn.base import clone

from toil.detectors import KNNDistance, StackedKNN, detector_from_config
from toil.errors import ConfigError


def brute_kth(q, D, k):
    return sorted(float(np.linalg.norm(q - d)) for d in D)[min(k, len(D)) - 1]


@pytest.mark.parametrize("k", [1, 2, 3])
def test_score_and_leave_one_out_threshold_match_brute_force(k):
    rng = np.random.default_rng(0)
    D = rng.normal(size=(12, 4))
    Q = np.vstack([rng.normal(size=(5, 4)), D[:2]])
    det = KNNDistance(n_neighbors=k).fit(D)
    np.testing.assert_allclose(det.score(Q), [brute_kth(q, D, k) for q in Q], rtol=1e-12)
    loo = max(brute_kth(D[i], np.delete(D, i, axis=0), k) for i in range(len(D)))
    assert det.threshold_ == pytest.approx(loo, rel=1e-12)


def test_own_points_are_covered_and_far_points_are_not():
    D = np.column_stack([np.linspace(0, 1, 11), np.zeros(11)])  # spacing 0.1
    det = KNNDistance().fit(D)
    assert det.threshold_ == pytest.approx(0.1)
    assert not det.is_anomaly(D).any()
    assert not det.is_anomaly(np.array([[0.55, 0.0]])).any()  # between two knots
    assert det.is_anomaly(np.array([[0.5, 0.2], [3.0, 0.0]])).all()


def test_one_point_set_covers_only_that_point():
    det = KNNDistance(3).fit(np.array([[1.0, 2.0]]))
    assert det.threshold_ == 0.0 and det.score(np.array([1.0, 2.0]))[0] == 0.0


def test_stacked_equals_separate_detectors_with_different_sizes():
    rng = np.random.default_rng(2)
    sets = [rng.normal(size=(n, 3)) for n in (2, 9, 5)]
    Q = rng.normal(size=(7, 3))
    for k in (1, 3):
        stacked = KNNDistance(k).stack(sets)
        assert isinstance(stacked, StackedKNN) and stacked.n_sets == 3
        for j, D in enumerate(sets):
            det = KNNDistance(k).fit(D)
            np.testing.assert_allclose(stacked.score(Q)[:, j], det.score(Q), rtol=1e-12)
            assert stacked.thresholds[j] == pytest.approx(det.threshold_)


def test_estimator_contract_and_config():
    det = KNNDistance(n_neighbors=2)
    assert clone(det).get_params() == {"n_neighbors": 2} and not hasattr(clone(det), "threshold_")
    assert det.fit(np.zeros((3, 2))) is det
    proto = detector_from_config({"_target_": "toil.detectors.KNNDistance", "name": "knn", "n_neighbors": 4})
    assert isinstance(proto, KNNDistance) and proto.n_neighbors == 4
    with pytest.raises(ConfigError, match="detector.n_neighbors"):
        detector_from_config({"_target_": "toil.detectors.KNNDistance", "n_neighbors": 0})
    with pytest.raises(ConfigError, match="detector._target_"):
        detector_from_config({"_target_": "os.system"})
