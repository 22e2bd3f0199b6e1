import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from toil.detectors import GaussianMMD, StackedMMD, median_heuristic


def brute_force_mmd(x, D, h):
    k = lambda a, b: np.exp(-np.sum((a - b) ** 2) / (2 * h * h))  # noqa: E731
    n = len(D)
    cross = sum(k(x, d) for d in D)
    gram = sum(k(a, b) for a in D for b in D)
    return np.sqrt(max(k(x, x) - 2.0 / n * cross + gram / n ** 2, 0.0))


@pytest.mark.parametrize("h", [0.1, 0.5, 2.0])
def test_score_matches_brute_force_double_loop(h):
    rng = np.random.default_rng(0)
    D = rng.normal(size=(15, 4))
    Q = np.vstack([rng.normal(size=(6, 4)), D[:3]])
    det = GaussianMMD(bandwidth=h).fit(D)
    expected = [brute_force_mmd(q, D, h) for q in Q]
    np.testing.assert_allclose(det.score(Q), expected, rtol=1e-10, atol=1e-12)
    assert det.threshold_ == pytest.approx(max(brute_force_mmd(x, D, h) for x in D), rel=1e-10)
    assert det.gram_term_ == pytest.approx(
        np.mean([[np.exp(-np.sum((a - b) ** 2) / (2 * h * h)) for b in D] for a in D]), rel=1e-12)


def test_flags_far_points_and_accepts_its_own_data():
    rng = np.random.default_rng(1)
    D = rng.normal(size=(20, 3))
    det = GaussianMMD(bandwidth=0.5).fit(D)
    assert not det.is_anomaly(D).any()
    far = D.mean(axis=0) + 20.0 * np.ones(3)
    assert det.is_anomaly(far[None]).all()
    assert det.score(far)[0] > det.threshold_


def test_stacked_scores_equal_separate_detectors_with_different_sizes():
    rng = np.random.default_rng(2)
    sets = [rng.normal(size=(n, 5)) for n in (7, 21, 13)]
    Q = rng.normal(size=(9, 5))
    stacked = StackedMMD(sets, bandwidth=0.7)
    for k, D in enumerate(sets):
        det = GaussianMMD(0.7).fit(D)
        np.testing.assert_allclose(stacked.score(Q)[:, k], det.score(Q), rtol=1e-12, atol=1e-12)
        assert stacked.thresholds[k] == pytest.approx(det.threshold_)


def test_median_heuristic_is_median_pairwise_distance():
    X = np.array([[0.0], [1.0], [3.0]])
    assert median_heuristic(X) == pytest.approx(2.0)  # distances 1, 2, 3


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), "wide"])
def test_bad_bandwidth_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="detector.bandwidth"):
        GaussianMMD(bandwidth=bad).fit(np.zeros((3, 2)))


finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(arrays(float, st.tuples(st.integers(1, 12), st.integers(1, 4)), elements=finite),
       st.floats(0.05, 5.0), st.randoms(use_true_random=False))
def test_properties_nonnegative_order_invariant(D, h, random):
    det = GaussianMMD(h).fit(D)
    Q = D + 0.3
    scores = det.score(Q)
    assert np.all(scores >= 0)
    perm = list(range(len(D)))
    random.shuffle(perm)
    np.testing.assert_allclose(GaussianMMD(h).fit(D[perm]).score(Q), scores, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(arrays(float, st.tuples(st.just(1), st.integers(1, 4)), elements=finite), st.floats(0.05, 5.0))
def test_zero_distance_to_a_one_point_set(D, h):
    det = GaussianMMD(h).fit(D)
    assert det.score(D)[0] == pytest.approx(0.0, abs=1e-7)
    assert det.threshold_ == pytest.approx(0.0, abs=1e-7)
