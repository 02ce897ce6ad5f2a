"""The evaluation's measures on known answers: path, travel, eigen metrics, FDD, the classifier."""

import numpy as np
import pytest

from stages.common.skeleton import HEAD, TAIL, body_length, contour_from_centerline
from stages.path2pose import classifier as cl
from stages.path2pose import evaluate as ev
from stages.path2pose.metrics import (
    ShapeSpace,
    feature_frechet,
    frechet_distance,
    path_cc,
    path_nmpjpe,
    pearson,
    travel_distance,
)
from tests.stages.path2pose_fixtures import crawl, windows_of

TINY_CLASSIFIER = cl.ClassifierConfig(channels=(4, 8, 8, 8, 8), epochs=3, batch_size=16, lr=1e-3)


@pytest.fixture(scope="module")
def windows() -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.concatenate([windows_of(crawl(120, rng)) for _ in range(3)]).astype(np.float32)


def test_identical_sequences_score_perfectly(windows):
    space = ShapeSpace(windows, 4)
    scores = ev.window_scores(windows, windows, space, n_init=5)
    assert np.allclose(scores["path_nmpjpe"], 0)
    assert np.allclose(scores["path_cc"], 1)
    assert np.allclose(scores["tail_travel_cc"], 1)
    # Eigenwave and eigenbody CC of a sequence with itself: 1, wherever the score varies.
    for column in [f"{k}{c}_cc" for k in ("ew", "eb") for c in range(1, 5)]:
        values = scores[column].dropna()
        assert len(values) > 0 and np.allclose(values, 1), column


def test_a_shifted_head_gives_the_shift_over_the_body_length(windows):
    real = windows[:, 5:]
    shift = np.array([0.3, -0.4])  # 0.5 long
    expected = (0.5 / body_length(real)).mean(axis=-1)
    assert np.allclose(path_nmpjpe(real[:, :, HEAD] + shift, real), expected)
    # A shifted path still correlates perfectly.
    assert np.allclose(path_cc(real[:, :, HEAD], real[:, :, HEAD] + shift), 1)


def test_pearson_and_travel_known_answers():
    t = np.arange(10.0)
    r, p = pearson(np.stack([t, t, t]), np.stack([2 * t + 1, -t, np.ones(10)]))
    assert r[0] == pytest.approx(1) and r[1] == pytest.approx(-1) and np.isnan(r[2])
    assert p[0] < 1e-6 and np.isnan(p[2])
    nodes = np.stack([np.linspace(0, 10, 12), np.zeros(12)], axis=-1)  # straight, length 10
    body = contour_from_centerline(nodes, np.full(10, 0.8))
    poses = body + np.stack([np.zeros(10), 3 * t], axis=-1)[:, None]  # sideways, 3 per frame
    assert np.allclose(travel_distance(poses, TAIL), 0.3 * t)


def test_frechet_distance_of_two_gaussians_matches_the_closed_form():
    # Commuting covariances: ||mu1 - mu2||^2 + sum (sqrt(s1) - sqrt(s2))^2.
    mu1, mu2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    s1, s2 = np.array([1.0, 4.0, 9.0]), np.array([4.0, 1.0, 1.0])
    closed = ((mu1 - mu2) ** 2).sum() + ((np.sqrt(s1) - np.sqrt(s2)) ** 2).sum()
    assert frechet_distance(mu1, np.diag(s1), mu2, np.diag(s2)) == pytest.approx(closed)
    # A rotated pair (non-diagonal, commuting) gives the same distance.
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    rotated = frechet_distance(q @ mu1, q @ np.diag(s1) @ q.T, q @ mu2, q @ np.diag(s2) @ q.T)
    assert rotated == pytest.approx(closed)
    # From samples: identical sets give about 0, and large samples approach the closed form.
    rng = np.random.default_rng(1)
    a = rng.normal(mu1, np.sqrt(s1), size=(20000, 3))
    b = rng.normal(mu2, np.sqrt(s2), size=(20000, 3))
    assert feature_frechet(a, a) == pytest.approx(0, abs=1e-6)
    assert feature_frechet(a, b) == pytest.approx(closed, rel=0.05)


def test_classifier_on_identical_sets_is_at_chance_and_separates_different_ones(windows):
    groups = np.arange(len(windows)) // 2
    same = cl.cross_validate(windows, windows.copy(), groups, TINY_CLASSIFIER, 3, seed=0)
    # A real window and its identical copy share a fold and get the same answer: one is right.
    assert [row["accuracy"] for row in same] == [0.5, 0.5, 0.5]
    rng = np.random.default_rng(2)
    noisy = windows + rng.normal(0, 2.0, windows.shape).astype(np.float32)
    strong = cl.ClassifierConfig(channels=(4, 8, 8, 8, 8), epochs=30, batch_size=16, lr=3e-3)
    rows = cl.cross_validate(windows, noisy, groups, strong, 3, seed=0)
    assert np.mean([row["accuracy"] for row in rows]) > 0.9
    assert np.mean([row["fp_rate"] for row in rows]) < 0.1


def test_classifier_features_and_bad_shapes(windows):
    model = cl.fit(
        windows[:16], np.r_[np.ones(8), np.zeros(8)].astype(np.int64), TINY_CLASSIFIER, seed=0
    )
    labels, features = cl.predict(model, windows[:5])
    assert labels.shape == (5,) and features.shape == (5, 8)
    assert np.abs(features).max() <= 1  # the Tanh before the output layer
    with pytest.raises(ValueError, match=r"classifier input must be \(B, 40, 22, 2\)"):
        cl.predict(model, windows[:2, :30])
    with pytest.raises(ValueError, match="2 sample groups cannot be split into 3 folds"):
        cl.folds_of(np.array([0, 0, 1, 1]), 3)


def test_anova_flags_a_trend_and_not_noise():
    rng = np.random.default_rng(0)
    flat = [rng.normal(1, 0.1, 30) for _ in range(4)]
    rising = [rng.normal(1 + 0.3 * k, 0.1, 30) for k in range(4)]
    assert ev.anova_p(flat) > 0.01
    assert ev.anova_p(rising) < 1e-6
    assert np.isnan(ev.anova_p([np.ones(3), np.ones(3)]))


def test_piece_windows_start_at_each_piece_and_are_head_centred():
    seq = np.cumsum(np.ones((5 + 35 * 3, 22, 2)), axis=0).astype(np.float32)[None]
    second = ev.piece_windows(seq, 2, 5, 35)
    assert second.shape == (1, 40, 22, 2)
    assert np.allclose(second[0, 0, HEAD], 0)
    assert np.allclose(second[0] + seq[0, 35, HEAD], seq[0, 35:75])
