"""Feature tracks: the view mask, the window / flow matrix W of (4), KLT on known image motion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from omniform.perception.camera import CameraModel
from omniform.perception.tracking import (
    KLTTracker,
    TrackHistory,
    TrackingError,
    in_view,
    view_mask,
    view_radii,
)
from omniform.world_sim.render import LABEL_SELF, LABEL_SKY, Renderer

R_BODY, H_BODY = 0.15, 0.3


@pytest.mark.parametrize("xi", [0.0, 0.5, 0.8, 1.0])
def test_view_mask_excludes_self_and_sky(xi: float) -> None:
    """Against the renderer's own labels: no masked-in pixel shows the robot's own body or the
    sky (it is computed independently, from the camera and robot geometry)."""
    cam = CameraModel.for_image(xi, 256, 256, 0.5)
    r_in, r_out = view_radii(cam, R_BODY, H_BODY, margin_px=1.0, border_px=4.0)
    mask = view_mask(cam, r_in, r_out)
    _, labels = Renderer(cam, R_BODY, H_BODY, seed=1).render(np.zeros((1, 3)), 0, labels=True)
    assert labels is not None
    inside = mask > 0
    assert not np.any(inside & (labels == LABEL_SELF))
    assert not np.any(inside & (labels == LABEL_SKY))
    # and it is tight: the self disc ends within margin + 2 px of r_in
    v, u = np.nonzero(labels == LABEL_SELF)
    r_self = np.hypot(u - cam.cx, v - cam.cy).max()
    assert r_in - 1.0 - 2.0 <= r_self <= r_in
    uv = np.array([[cam.cx, cam.cy], [cam.cx + r_in + 1, cam.cy], [np.nan, 0.0]])
    assert in_view(uv, cam, r_in, r_out).tolist() == [False, True, False]


def test_window_and_flow_matrix() -> None:
    """W holds only tracks seen in every window frame, flows relative to the first frame."""
    cam = CameraModel.for_image(1.0, 64, 64, 0.5)
    h = TrackHistory(cam, window=3)
    rng = np.random.default_rng(0)
    base = rng.uniform(10, 50, (6, 2))
    for j in range(6):
        ids = np.arange(6)
        if j == 4:
            ids = ids[ids != 2]  # track 2 missing in frame 4
        uv = base[ids] + j * np.array([1.0, -0.5])
        h.push(ids[::-1], uv[::-1], t=0.1 * j)  # order does not matter
    w = h.window()
    assert w.n_frames == 4  # window + 1 frames
    assert w.ids.tolist() == [0, 1, 3, 4, 5]
    np.testing.assert_allclose(w.times, [0.2, 0.3, 0.4, 0.5])
    W = w.W
    assert W.shape == (5, 6)
    f = cam.focal_px
    np.testing.assert_allclose(W[:, 0::2], np.tile([1 / f, 2 / f, 3 / f], (5, 1)))
    np.testing.assert_allclose(W[:, 1::2], np.tile([-0.5 / f, -1 / f, -1.5 / f], (5, 1)))
    np.testing.assert_allclose(w.positions, (w.pixels - [cam.cx, cam.cy]) / f)
    assert len(w.live_ids) == 6


def test_history_rejects_bad_input() -> None:
    cam = CameraModel.for_image(1.0, 64, 64, 0.5)
    h = TrackHistory(cam, window=2)
    with pytest.raises(TrackingError, match="duplicate"):
        h.push(np.array([1, 1]), np.zeros((2, 2)), 0.0)
    with pytest.raises(TrackingError, match="non-finite"):
        h.push(np.array([1]), np.array([[np.nan, 0.0]]), 0.0)
    with pytest.raises(TrackingError, match=r"\(M, 2\)"):
        h.push(np.array([1, 2]), np.zeros((3, 2)), 0.0)
    with pytest.raises(TrackingError, match="integers"):
        h.push(np.array([1.5]), np.zeros((1, 2)), 0.0)
    h.push(np.array([1]), np.zeros((1, 2)), 1.0)
    with pytest.raises(TrackingError, match="after"):
        h.push(np.array([1]), np.zeros((1, 2)), 1.0)
    with pytest.raises(TrackingError, match="window"):
        TrackHistory(cam, window=0)
    assert h.window().ids.tolist() == [1]


def _texture(rng: np.random.Generator, size: int) -> np.ndarray:
    import cv2

    small = rng.uniform(0, 255, (size // 8, size // 8)).astype(np.float32)
    big = cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    return np.asarray(np.clip(big, 0, 255).astype(np.uint8))


def test_klt_recovers_known_motion() -> None:
    """A textured image rotated about the image centre by 1 degree per frame (what a turning
    omnidirectional camera sees of the ground): KLT tracks follow the rotation to < 0.2 px,
    ids stay stable, no track enters the masked self disc, the count is topped up."""
    import cv2

    cam = CameraModel.for_image(1.0, 256, 256, 0.5)
    r_in, r_out = view_radii(cam, R_BODY, H_BODY)
    klt = KLTTracker(cam, r_in, r_out, max_tracks=150, min_distance_px=6.0)
    rng = np.random.default_rng(3)
    tex = _texture(rng, 256)
    prev: dict[int, np.ndarray] = {}
    errs = []
    for j in range(6):
        M = cv2.getRotationMatrix2D((cam.cx, cam.cy), -1.0 * j, 1.0)
        img = cv2.warpAffine(
            tex, M, (256, 256), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
        )
        ids, uv = klt.track(img)
        assert len(ids) == len(set(ids.tolist()))
        r = np.hypot(uv[:, 0] - cam.cx, uv[:, 1] - cam.cy)
        assert np.all((r > r_in) & (r < r_out))
        a = math.radians(1.0)
        for i, p in zip(ids.tolist(), uv, strict=True):
            if i in prev:
                q = prev[i] - [cam.cx, cam.cy]
                want = np.array(
                    [
                        math.cos(a) * q[0] - math.sin(a) * q[1],
                        math.sin(a) * q[0] + math.cos(a) * q[1],
                    ]
                ) + [cam.cx, cam.cy]
                errs.append(float(np.linalg.norm(p - want)))
        prev = {i: p for i, p in zip(ids.tolist(), uv, strict=True)}
        assert len(ids) >= 0.85 * 150 or j == 0
    assert len(errs) > 300
    assert np.median(errs) < 0.2
    with pytest.raises(TrackingError, match="uint8"):
        klt.track(np.zeros((256, 256), dtype=np.float32))
