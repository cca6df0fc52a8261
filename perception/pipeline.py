"""The follower's perception: frames -> feature tracks -> segmentation -> leader track -> estimate.

Public interface (interface 4 of the brief)::

    perc = FollowerPerception(camera, world, robot, config=None)
    est = perc.process_image(image_u8_hw, t)      # rendered "mono8" frames (KLT tracking)
    est = perc.process_features(ids, uv, t)       # "features" frames (ids + pixels given)

``est`` is a frozen :class:`LeaderEstimate`. It is work in progress until the segmentation and
the leader track land in this module (see the module docstrings of tracking / segmentation /
leader_track).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from omniform.deploy.scenario import RobotSpec, Scenario, WorldSpec
from omniform.perception.camera import CameraModel

FloatArray = NDArray[np.float64]

__all__ = ["FollowerPerception", "LeaderEstimate", "PerceptionConfig", "PerceptionError"]


class PerceptionError(ValueError):
    """Bad input to the perception pipeline (frame shape/dtype, ids/uv mismatch, bad config)."""


@dataclass(frozen=True)
class PerceptionConfig:
    """Tuning of the follower's perception (defaults are the benchmarked ones).

    Attributes:
        window: m, the number of flows per track in W (the window holds m + 1 frames). Default 10
            so that 5k <= 2m holds for k = 4 motions (the ground plus three robots).
        method: segmentation method, ``"robust"`` (ground-plane registration + grouping) or
            ``"paper"`` (the paper's leading-singular-vector threshold, the baseline).
        max_tracks: KLT tracks kept (re-detection tops up to this number).
        min_track_distance_px: minimum distance between detected corners.
        quality_level: goodFeaturesToTrack quality level.
        lk_win: Lucas-Kanade window size (px); lk_levels: pyramid levels.
        fb_threshold_px: forward-backward error above which a track is dropped.
        pixel_noise: expected tracking noise (px, 1 sigma), sets residual thresholds and R.
        min_group_tracks: smallest group of moving tracks that counts as an object.
        gate_chi2: Mahalanobis gate (chi-square, 4 dof: position + feed-forward).
        lost_after: seconds without an associated group after which the leader is lost.
        accel_noise: process noise of the leader track (calibrated units / s^2, 1 sigma).
        reacquire: after a loss, re-initialise on the group nearest the desired position.
        self_mask_margin_px: margin added to the disc that masks the robot's own body.
    """

    window: int = 10
    method: str = "robust"
    max_tracks: int = 300
    min_track_distance_px: float = 7.0
    quality_level: float = 0.01
    lk_win: int = 15
    lk_levels: int = 3
    fb_threshold_px: float = 1.0
    pixel_noise: float = 0.5
    min_group_tracks: int = 3
    gate_chi2: float = 18.47
    lost_after: float = 1.0
    accel_noise: float = 1.5
    reacquire: bool = False
    self_mask_margin_px: float = 4.0


@dataclass(frozen=True)
class LeaderEstimate:
    """What the follower's perception yields per frame.

    Attributes:
        t: frame time (s).
        ok: a fresh leader measurement passed the gate this frame (usable for control).
        lost: the leader is declared lost (no gated measurement for ``lost_after`` s): stop.
        xy: ``(2,)`` calibrated image position of the leader's reference point (filtered).
        polar: ``(2,)`` ``(r, alpha)`` of ``xy``.
        d: ``(2,)`` Cartesian feed-forward ``d_lf`` (14), calibrated units / s.
        d_polar: ``(2,)`` ``(r_dot, alpha_dot)`` form of ``d``.
        u_f: ``(2,)`` the follower's own ``(v, omega)`` estimated from the background (13).
        n_tracks: tracks in this frame's segmentation; n_groups: moving groups found.
        timings: seconds per stage (``track``, ``segment``, ``ego``, ``filter``, ``total``).
    """

    t: float
    ok: bool
    lost: bool
    xy: FloatArray
    polar: FloatArray
    d: FloatArray
    d_polar: FloatArray
    u_f: FloatArray
    n_tracks: int
    n_groups: int
    timings: dict[str, float] = field(default_factory=dict)


class FollowerPerception:
    """Stateful per-follower perception (see the module docstring)."""

    def __init__(
        self,
        camera: CameraModel,
        world: WorldSpec,
        robot: RobotSpec,
        config: PerceptionConfig | None = None,
        *,
        leader_start: tuple[float, float, float] | None = None,
    ) -> None:
        """``robot`` is this follower's spec (its ``start`` pose, ``r_d``/``alpha_d``).
        ``leader_start`` is the start pose (x, y, theta rad) of the robot it follows, from the
        scenario (the follower knows where its leader starts relative to itself); without it the
        track starts on the moving group nearest the desired position. :meth:`from_scenario`
        fills it in."""
        self.leader_start = leader_start
        self.camera = camera
        self.world = world
        self.robot = robot
        self.config = config if config is not None else PerceptionConfig()

    @classmethod
    def from_scenario(
        cls,
        scenario: Scenario,
        name: str,
        camera: CameraModel | None = None,
        config: PerceptionConfig | None = None,
    ) -> FollowerPerception:
        """The perception of follower ``name`` of ``scenario`` (camera from the world spec if
        not given; the leader's start pose from its robot entry)."""
        robot = scenario.robot(name)
        if robot.follows is None:
            raise PerceptionError(f"robot {name!r} is not a follower")
        w = scenario.world
        cam = camera or CameraModel.for_image(
            w.xi, w.image_size[0], w.image_size[1], w.mount_height
        )
        leader = scenario.robot(robot.follows)
        return cls(cam, w, robot, config, leader_start=leader.start)

    def process_image(self, image: NDArray[np.uint8], t: float) -> LeaderEstimate:
        """One rendered ``(H, W) uint8`` frame at time ``t``."""
        raise NotImplementedError("lands with perception/tracking.py")

    def process_features(
        self, ids: NDArray[np.int32], uv: NDArray[np.float32], t: float
    ) -> LeaderEstimate:
        """One ``features`` frame: ``ids (M,)`` stable across frames, ``uv (M, 2)`` pixels."""
        raise NotImplementedError("lands with perception/segmentation.py")
