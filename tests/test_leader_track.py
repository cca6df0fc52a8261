"""Leader track (filterpy KF) and the body model: dropouts, crossing robots, loss, PSD
covariance; the reference-point correction against the projected body."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from omniform.perception.camera import project, radius_for_ground_distance
from omniform.perception.leader_track import BodyModel, LeaderTrack, TrackError, TrackParams

DT = 0.05
SIG = 0.002  # measurement noise of the position (calibrated), ~0.5 px at f = 272


def _R(var_p: float = SIG**2, var_d: float = 0.01**2) -> np.ndarray:
    return np.diag([var_p, var_p, var_d, var_d])


def _leader(t: float) -> tuple[np.ndarray, np.ndarray]:
    """A leader moving on a circle of radius 0.6 in the image at 0.3 rad/s: (xy, velocity)."""
    a = 0.3 * t
    return 0.6 * np.array([math.cos(a), math.sin(a)]), 0.18 * np.array([-math.sin(a), math.cos(a)])


def test_follows_through_dropout() -> None:
    """Ten frames (0.5 s) without a measurement: the track coasts, stays within a few pixels,
    re-associates afterwards and is never lost (lost_after = 1 s)."""
    rng = np.random.default_rng(0)
    tr = LeaderTrack(_leader(0.0)[0], 0.0, TrackParams(lost_after=1.0))
    worst_coast = 0.0
    for k in range(1, 120):
        t = k * DT
        xy, v = _leader(t)
        if 40 <= k < 50:  # dropout
            res = tr.step(t, np.zeros(2), np.zeros((0, 4)), np.zeros((0, 4, 4)))
            assert not res.ok and not res.lost
            worst_coast = max(worst_coast, float(np.linalg.norm(tr.xy - xy)))
            continue
        z = np.concatenate([xy + rng.normal(0, SIG, 2), v + rng.normal(0, 0.01, 2)])
        res = tr.step(t, np.zeros(2), z[None, :], _R()[None])
        assert res.ok and not res.lost
        if k > 20:
            assert np.linalg.norm(tr.xy - xy) < 4 * SIG + 0.002
        if k > 20:  # within 3 sigma of the d measurement noise (0.01 per component)
            assert np.linalg.norm(tr.d - v) < 3 * math.sqrt(2) * 0.01
    # coasting with a constant velocity on a curved path: error ~ |a| t^2 / 2 = 0.027 t^2
    assert worst_coast < 0.02


def test_ego_motion_input_is_used() -> None:
    """The follower's own image motion H u_f enters as the control input: a leader whose image
    moves only because the follower turns is predicted without lag and d stays ~0."""
    tr = LeaderTrack(np.array([0.6, 0.0]), 0.0)
    w = 0.5  # image rotation rate from the follower turning
    for k in range(1, 60):
        t = k * DT
        xy = 0.6 * np.array([math.cos(-w * t), math.sin(-w * t)])
        ego = -w * np.array([-xy[1], xy[0]])  # exact image velocity of the point
        z = np.concatenate([xy, np.zeros(2)])
        res = tr.step(t, ego, z[None], _R()[None])
        assert res.ok
        assert np.all(res.m2[np.isfinite(res.m2)] < 1.0)
    assert np.linalg.norm(tr.d) < 1e-3


def test_rejects_the_wrong_robot_when_two_cross() -> None:
    """Two robots cross in the image with different image velocities; at every frame both are
    candidates. The track keeps its own robot (the other one is far in d), through the crossing."""
    rng = np.random.default_rng(1)
    own0, own_v = np.array([0.5, -0.2]), np.array([0.0, 0.2])
    oth0, oth_v = np.array([0.7, 0.0]), np.array([-0.2, 0.0])
    tr = LeaderTrack(own0, 0.0)
    for k in range(1, 41):
        t = k * DT
        own = own0 + own_v * t
        oth = oth0 + oth_v * t
        cands = np.array(
            [
                np.concatenate([oth + rng.normal(0, SIG, 2), oth_v]),
                np.concatenate([own + rng.normal(0, SIG, 2), own_v]),
            ]
        )
        res = tr.step(t, np.zeros(2), cands, np.stack([_R(), _R()]))
        assert res.ok
        assert res.chosen == 1, (k, res.m2)
        assert np.linalg.norm(tr.xy - own) < 0.01
    # the paths crossed: at t = 1 s both are at (0.5, 0.0)
    np.testing.assert_allclose(own0 + own_v * 1.0, oth0 + oth_v * 1.0, atol=1e-12)


def test_declared_lost_after_the_bound() -> None:
    params = TrackParams(lost_after=0.5)
    tr = LeaderTrack(np.array([0.6, 0.0]), 0.0, params)
    empty = (np.zeros((0, 4)), np.zeros((0, 4, 4)))
    lost_at = None
    for k in range(1, 40):
        t = k * DT
        res = tr.step(t, np.zeros(2), *empty)
        if res.lost and lost_at is None:
            lost_at = t
    assert lost_at is not None
    assert 0.5 < lost_at <= 0.5 + DT + 1e-9
    # once lost it stays lost, even if a measurement comes (the follower has stopped)
    res = tr.step(2.1, np.zeros(2), np.array([[0.6, 0.0, 0.0, 0.0]]), _R()[None])
    assert res.lost and not res.ok
    # a measurement outside the gate is not an update either
    tr2 = LeaderTrack(np.array([0.6, 0.0]), 0.0, params)
    res = tr2.step(DT, np.zeros(2), np.array([[-0.6, 0.3, 0.0, 0.0]]), _R()[None])
    assert not res.ok and res.m2[0] > params.gate_chi2


def test_hold_is_not_a_loss() -> None:
    """A static scene holds the track: no loss however long, the position kept, d zeroed."""
    tr = LeaderTrack(np.array([0.6, 0.1]), 0.0, TrackParams(lost_after=0.5))
    for k in range(1, 60):
        tr.hold(k * DT)
    assert not tr.lost
    np.testing.assert_allclose(tr.xy, [0.6, 0.1])
    np.testing.assert_allclose(tr.d, 0.0)
    res = tr.step(60 * DT, np.zeros(2), np.array([[0.6, 0.1, 0.0, 0.0]]), _R()[None])
    assert res.ok
    with pytest.raises(TrackError, match="backwards"):
        tr.hold(0.0)


@given(
    seed=st.integers(0, 2**16),
    steps=st.integers(1, 40),
    p_meas=st.floats(0.0, 1.0),
    var_p=st.floats(1e-8, 1e-2),
    var_d=st.floats(1e-8, 1.0),
)
@settings(max_examples=60)
def test_covariance_stays_symmetric_psd(
    seed: int, steps: int, p_meas: float, var_p: float, var_d: float
) -> None:
    rng = np.random.default_rng(seed)
    tr = LeaderTrack(rng.uniform(-0.8, 0.8, 2), 0.0, TrackParams(lost_after=100.0))
    t = 0.0
    for _ in range(steps):
        t += float(rng.uniform(0.001, 0.2))
        if rng.random() < p_meas:
            z = np.concatenate([tr.xy + rng.normal(0, 0.01, 2), rng.normal(0, 0.2, 2)])
            tr.step(t, rng.normal(0, 0.3, 2), z[None], _R(var_p, var_d)[None])
        else:
            tr.step(t, rng.normal(0, 0.3, 2), np.zeros((0, 4)), np.zeros((0, 4, 4)))
        P = tr.P
        np.testing.assert_allclose(P, P.T, atol=1e-12)
        assert np.min(np.linalg.eigvalsh(P)) > -1e-12
        assert np.all(np.isfinite(tr.xy)) and np.all(np.isfinite(tr.d))


def test_track_bad_input() -> None:
    with pytest.raises(TrackError, match="gate_chi2"):
        TrackParams(gate_chi2=0.0)
    with pytest.raises(TrackError, match="finite"):
        LeaderTrack(np.array([np.nan, 0.0]), 0.0)
    tr = LeaderTrack(np.zeros(2), 1.0)
    with pytest.raises(TrackError, match="backwards"):
        tr.step(0.5, np.zeros(2), np.zeros((0, 4)), np.zeros((0, 4, 4)))
    with pytest.raises(TrackError, match="covariances"):
        tr.step(1.1, np.zeros(2), np.zeros((2, 4)), np.zeros((1, 4, 4)))
    # a non-finite candidate is ignored, not used
    res = tr.step(1.2, np.zeros(2), np.array([[np.nan, 0, 0, 0]]), _R()[None])
    assert not res.ok


@pytest.mark.parametrize("xi", [0.0, 0.5, 0.8, 1.0])
def test_body_model_reference_correction(xi: float) -> None:
    """Points uniform over the visible surface (the "surface" density) of a robot at distance D:
    the corrected centroid lands on the projected body centre (to table accuracy), and the
    silhouette midrange of dense points too; the uncorrected centroid is biased."""
    mount, R, Hh = 0.5, 0.15, 0.3
    ref_depth = mount - Hh / 2
    body = BodyModel.build(xi, mount, R, Hh, density="surface")
    rng = np.random.default_rng(2)
    for D, bearing in ((0.8, 0.3), (1.5, -2.0), (3.0, 1.0)):
        # dense uniform surface samples, rotated to the bearing
        n = 40000
        top = np.stack(
            [R * np.sqrt(rng.uniform(0, 1, n // 4)), rng.uniform(-math.pi, math.pi, n // 4)], 1
        )
        pts_top = np.stack(
            [
                D + top[:, 0] * np.cos(top[:, 1]),
                top[:, 0] * np.sin(top[:, 1]),
                np.full(n // 4, -(mount - Hh)),
            ],
            1,
        )
        az = rng.uniform(-math.pi, math.pi, n)
        zz = rng.uniform(0, Hh, n)
        side = np.stack([D + R * np.cos(az), R * np.sin(az), -(mount - zz)], 1)
        side = side[np.cos(az) < -R / D]
        # area weights: top pi R^2 for n/4 samples, side 2 pi R H for n samples over the circle
        w_top = math.pi * R * R / (n // 4)
        w_side = 2 * math.pi * R * Hh / n
        c, s = math.cos(bearing), math.sin(bearing)
        allp = np.concatenate([pts_top, side])
        rot = np.stack(
            [c * allp[:, 0] - s * allp[:, 1], s * allp[:, 0] + c * allp[:, 1], allp[:, 2]], 1
        )
        xy, _ = project(rot, xi)
        w = np.concatenate([np.full(len(pts_top), w_top), np.full(len(side), w_side)])
        cen = (w[:, None] * xy).sum(0) / w.sum()
        truth, _ = project(np.array([[c * D, s * D, -ref_depth]]), xi)
        r_true = float(radius_for_ground_distance(D, xi, ref_depth))
        scale = r_true  # relative errors
        est = body.reference(cen)[0]
        assert np.linalg.norm(est - truth[0]) < 0.005 * scale
        mid = body.reference_midrange(xy)
        assert np.linalg.norm(mid - truth[0]) < 0.01 * scale
        assert np.linalg.norm(cen - truth[0]) > 2 * np.linalg.norm(est - truth[0])
        # the velocity map is the Jacobian of the correction (finite differences)
        f = np.array([0.03, -0.02])
        eps = 1e-6
        num = (body.reference(cen + eps * f)[0] - body.reference(cen - eps * f)[0]) / (2 * eps)
        np.testing.assert_allclose(body.velocity(cen, f)[0], num, rtol=0.05, atol=1e-5)
    with pytest.raises(TrackError, match="density"):
        BodyModel.build(xi, mount, R, Hh, density="paint")
