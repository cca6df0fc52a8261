"""Motion segmentation: the paper's baseline in its ideal case, the robust method under noise and
in the degenerate cases (steady formation, shared subspace directions, few leader tracks)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from perception_synth import make_scene

from omniform.perception import segmentation as sg
from omniform.perception.leader_track import BodyModel

XIS = (0.0, 0.5, 0.8, 1.0)
THREE = [
    ((1.0, 0.0, 0.0), (0.5, 0.0)),
    ((0.3, 1.2, -1.0), (0.4, 0.5)),
    ((-0.8, -0.9, 0.5), (0.3, -0.3)),
]


def _robust(scene, noise_px: float) -> sg.Segmentation:
    cam = scene.camera
    body = BodyModel.build(cam.xi, cam.mount_height, 0.15, 0.3)
    return sg.segment(
        scene.tracks,
        xi=cam.xi,
        ground_depth=cam.mount_height,
        noise=max(noise_px, 0.05) / cam.focal_px,
        extent=body.extent_at,
        times=scene.times,
    )


def _robust_full(scene, noise_px: float) -> sg.Segmentation:
    """As the pipeline calls it (flow tolerance from the body model)."""
    cam = scene.camera
    body = BodyModel.build(cam.xi, cam.mount_height, 0.15, 0.3)
    return sg.segment_ground_motion(
        scene.tracks,
        cam.xi,
        cam.mount_height,
        noise=max(noise_px, 0.05) / cam.focal_px,
        extent=body.extent_at,
        times=scene.times,
        motion_tolerance=lambda r: body.spread_at(r) + 0.1,
    )


def test_paper_method_ideal_case() -> None:
    """Static camera, one compact leader: the ground rows of W are zero, the leader's rows
    nearly equal, so the leading singular vector separates them exactly (Section II-B)."""
    for xi in XIS:
        rng = np.random.default_rng(2)
        sc = make_scene(
            rng, xi, [((1.0, 0.5, 0.0), (0.5, 0.0))], follower_u=(0.0, 0.0), noise_px=0.5
        )
        seg = sg.segment(sc.tracks, method="paper")
        assert seg.n_motions == 2
        assert sg.misclassification_rate(seg.labels, sc.labels) == 0.0
        # the background is the largest group: label 0 is the ground
        assert np.all(seg.labels[sc.labels == -1] == 0)


@pytest.mark.parametrize("xi", XIS)
@pytest.mark.parametrize("noise_px", [0.0, 1.0])
def test_robust_three_robots_error_bound(xi: float, noise_px: float) -> None:
    """Moving camera, three robots (one in steady formation): the robust method finds k = 4
    motions and misclassifies at most 2% of the tracks at 1 px noise (the benchmark goal), none
    without noise. The paper's method, outside its ideal case, misclassifies > 10%."""
    rng = np.random.default_rng(1)
    sc = make_scene(rng, xi, THREE, noise_px=noise_px)
    seg = _robust_full(sc, noise_px)
    err = sg.misclassification_rate(seg.labels, sc.labels)
    assert seg.n_motions == 4
    assert err <= (0.0 if noise_px == 0.0 else 0.02), err
    paper = sg.segment(sc.tracks, method="paper")
    assert sg.misclassification_rate(paper.labels, sc.labels) > 0.1


@pytest.mark.parametrize("xi", [0.5, 1.0])
def test_steady_formation_leader_still_in_image(xi: float) -> None:
    """The leader drives exactly like the follower: it stands still in the image, a zero row of
    W lies in every subspace; the ground registration still separates it at 1 px noise."""
    rng = np.random.default_rng(5)
    sc = make_scene(rng, xi, [((1.0, 0.0, 0.0), (0.5, 0.0))], follower_u=(0.5, 0.0), noise_px=1.0)
    disp = np.linalg.norm(sc.tracks[sc.labels == 0, -1] - sc.tracks[sc.labels == 0, 0], axis=1)
    assert np.median(disp) * sc.camera.focal_px < 2.0  # the leader is (nearly) still
    seg = _robust(sc, 1.0)
    assert seg.n_motions == 2
    assert sg.misclassification_rate(seg.labels, sc.labels) <= 0.02
    # the generic subspace method cannot (documented): it puts the still leader in the ground
    gen = sg.segment(sc.tracks)  # no camera -> sequential subspaces
    leader_labels = gen.labels[sc.labels == 0]
    assert np.mean(leader_labels == 0) > 0.5


def test_shared_subspace_directions() -> None:
    """Two robots driving side by side with the same velocity (identical motion: their flow
    subspaces coincide) plus one with the same rotation rate as the camera: separated by the
    ground model and spatial grouping."""
    rng = np.random.default_rng(9)
    robots = [
        ((1.2, 0.8, 0.3), (0.4, 0.2)),
        ((1.2, -0.8, 0.3), (0.4, 0.2)),
        ((-1.0, 0.5, 0.0), (0.6, 0.2)),
    ]
    sc = make_scene(rng, 1.0, robots, follower_u=(0.3, 0.2), noise_px=0.5)
    seg = _robust(sc, 0.5)
    assert seg.n_motions == 4
    assert sg.misclassification_rate(seg.labels, sc.labels) <= 0.02


def test_leader_with_few_tracks() -> None:
    """A leader covering 5 tracks among ~250 is still its own group."""
    rng = np.random.default_rng(4)
    sc = make_scene(rng, 0.8, [((1.0, 0.3, 0.0), (0.6, 0.3))], n_robot=5, noise_px=0.5)
    assert int(np.sum(sc.labels == 0)) == 5
    seg = _robust(sc, 0.5)
    assert seg.n_motions == 2
    assert np.all(seg.labels[sc.labels == 0] == 1)
    assert np.mean(seg.labels[sc.labels == -1] == 0) >= 0.99


def test_short_window_and_static_scene() -> None:
    """Two frames are enough; a static camera with nothing moving gives one motion."""
    rng = np.random.default_rng(6)
    sc = make_scene(rng, 1.0, [((1.0, 0.3, 0.0), (0.6, 0.3))], frames=2)
    seg = _robust(sc, 0.0)
    assert seg.n_motions == 2
    assert sg.misclassification_rate(seg.labels, sc.labels) <= 0.02
    still = make_scene(
        rng, 1.0, [((1.0, 0.3, 0.0), (0.0, 0.0))], follower_u=(0.0, 0.0), noise_px=0.5
    )
    seg = _robust(still, 0.5)
    assert seg.n_motions == 1


def test_generic_subspace_data() -> None:
    """The generic entry point on any multi-body flow matrix: three independent 4-dimensional
    subspaces of R^20 (Hopkins155-like affine motions), noise 1e-3: k and labels recovered."""
    rng = np.random.default_rng(3)
    sizes = (120, 60, 30)
    rows, truth = [], []
    for k, n in enumerate(sizes):
        basis = np.linalg.qr(rng.normal(size=(20, 4)))[0]
        rows.append(rng.normal(size=(n, 4)) @ basis.T)
        truth += [k] * n
    W = np.concatenate(rows) + rng.normal(0, 1e-3, (sum(sizes), 20))
    seg = sg.segment(W, dim=4)
    assert seg.n_motions == 3
    assert sg.misclassification_rate(seg.labels, np.array(truth)) <= 0.02
    # the largest motion is labelled 0
    assert np.all(seg.labels[:120] == 0)


def test_flow_matrix_layout() -> None:
    T = np.arange(2 * 3 * 2, dtype=float).reshape(2, 3, 2) ** 2
    W = sg.flow_matrix(T)
    assert W.shape == (2, 4)
    np.testing.assert_allclose(W[:, 0], T[:, 1, 0] - T[:, 0, 0])
    np.testing.assert_allclose(W[:, 3], T[:, 2, 1] - T[:, 0, 1])


@given(
    labels=st.lists(st.integers(0, 3), min_size=1, max_size=40),
    perm=st.permutations([0, 1, 2, 3]),
    flips=st.lists(st.integers(0, 39), max_size=5),
)
@settings(max_examples=100)
def test_misclassification_rate_properties(labels, perm, flips) -> None:
    """Invariant to relabelling; each flipped label costs at most 1/n."""
    t = np.array(labels)
    p = np.array([perm[v] for v in labels])
    assert sg.misclassification_rate(p, t) == 0.0
    q = p.copy()
    fl = sorted({f for f in flips if f < len(q)})
    for f in fl:
        q[f] = 9
    assert sg.misclassification_rate(q, t) <= len(fl) / len(t) + 1e-12


def test_bad_input() -> None:
    with pytest.raises(sg.SegmentationError, match="trajectories"):
        sg.segment(np.zeros(5))
    with pytest.raises(sg.SegmentationError, match="2m"):
        sg.segment(np.zeros((4, 3)))
    with pytest.raises(sg.SegmentationError, match="non-finite"):
        sg.segment(np.full((4, 3, 2), np.nan), xi=1.0, ground_depth=0.5)
    with pytest.raises(sg.SegmentationError, match="method"):
        sg.segment(np.zeros((4, 4)), method="magic")
    with pytest.raises(sg.SegmentationError, match="dim"):
        sg.segment(np.zeros((4, 4)), dim=4)
    with pytest.raises(sg.SegmentationError, match="shape"):
        sg.misclassification_rate([0, 1], [0])
    assert math.isclose(sg.misclassification_rate([], []), 0.0)
