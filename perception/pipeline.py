"""The follower's perception: frames -> feature tracks -> segmentation -> leader track -> estimate.

Public interface (interface 4 of the brief)::

    perc = FollowerPerception(camera, world, robot, config=None)
    est = perc.process_image(image_u8_hw, t)      # rendered "mono8" frames (KLT tracking)
    est = perc.process_features(ids, uv, t)       # "features" frames (ids + pixels given)

``est`` is a frozen :class:`LeaderEstimate`; ``perc.last`` holds the frame's
:class:`FrameDiagnostics` (labels, groups). Stages: ``tracking`` (KLT or given features, masks,
the window), ``segmentation`` (paper baseline or robust), ``egomotion`` (13)-(14),
``leader_track`` (reference-point correction and the Kalman filter).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from omniform.deploy.scenario import RobotSpec, Scenario, WorldSpec
from omniform.perception.camera import (
    CameraModel,
    feedforward_matrix,
    interaction_matrix,
    polar_to_cartesian,
    project,
    to_polar,
)
from omniform.perception.egomotion import EgoMotionError, estimate_ego_motion, feedforward_polar
from omniform.perception.leader_track import BodyModel, LeaderTrack, TrackParams
from omniform.perception.segmentation import (
    METHODS,
    SegmentationError,
    segment_ground_motion,
    segment_paper,
)
from omniform.perception.tracking import (
    KLTTracker,
    TrackHistory,
    TrackingError,
    in_view,
    view_radii,
)
from omniform.robots.unicycle import relative_pose

FloatArray = NDArray[np.float64]

__all__ = [
    "FollowerPerception",
    "FrameDiagnostics",
    "GroupInfo",
    "LeaderEstimate",
    "PerceptionConfig",
    "PerceptionError",
]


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
        accel_noise: process noise of the leader track: relative acceleration (m/s^2, 1 sigma),
            mapped to calibrated units through G of (8) at the expected leader position.
        init_d_std: initial uncertainty of the leader's relative velocity (m/s), mapped alike.
        reacquire: after a loss, re-initialise on the group nearest the desired position.
        self_mask_margin_px: margin added to the disc that masks the robot's own body.
        velocity_frames: L, the last frames over which image velocities and u_f are taken
            (u_f is estimated for each of the L - 1 steps; the reported u_f is the last one).
        reference: how a group's reference point is found on features frames, ``"midrange"``
            (silhouette extremes, density-free), ``"outer"`` (the outermost extreme alone) or
            ``"centroid"`` (centroid through the density table).
        reference_image: the same for rendered frames (default ``"outer"``: the bottom rim of a
            robot against the ground rarely yields KLT corners, the far rim of its top does).
        velocity_from: the reference point's image velocity from the median of the group's
            track velocities mapped through the body model (``"tracks"``) or from the slope of
            the per-frame reference points (``"reference"``, noisier).
        reference_bias_px: model allowance in the reference point's measurement noise
            (features frames).
        image_bias_px: the same for rendered frames: KLT corners are sparse and uneven on a
            robot's image, and some sit on its silhouette, so one frame's reference point
            wanders by a few pixels as tracks come and go.
        static_speed: below this |v_f| (m/s) and |omega_f| (rad/s), with no moving group in the
            image, the scene is static: the leader track holds (a standing leader is not lost).
    """

    window: int = 10
    method: str = "robust"
    max_tracks: int = 300
    min_track_distance_px: float = 7.0
    quality_level: float = 0.01
    lk_win: int = 11
    lk_levels: int = 2
    fb_threshold_px: float = 1.0
    pixel_noise: float = 0.5
    min_group_tracks: int = 3
    gate_chi2: float = 18.47
    lost_after: float = 1.0
    accel_noise: float = 0.7
    init_d_std: float = 0.5
    reacquire: bool = False
    self_mask_margin_px: float = 4.0
    velocity_frames: int = 4
    reference: str = "midrange"
    reference_image: str = "outer"
    velocity_from: str = "tracks"
    reference_bias_px: float = 0.5
    image_bias_px: float = 4.0
    static_speed: float = 0.02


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


@dataclass(frozen=True)
class GroupInfo:
    """One moving group of a frame: ``label`` in the segmentation, ``n_tracks``, its centroid
    ``(2,)`` (calibrated) and ``centroid_polar`` ``(r, alpha)``, the corrected ``reference``
    point ``(2,)``, the ``mean_flow`` ``(2,)`` of its tracks (calibrated / s), the measured
    feed-forward ``d`` ``(2,)`` at the reference point."""

    label: int
    n_tracks: int
    centroid: FloatArray
    centroid_polar: FloatArray
    reference: FloatArray
    mean_flow: FloatArray
    d: FloatArray


@dataclass(frozen=True)
class FrameDiagnostics:
    """Everything a frame produced, for benchmarks and telemetry: track ids ``(n,)`` and their
    labels ``(n,)`` (0 = background), the groups, the index of the group associated with the
    leader (``-1``: none), the segmentation's number of motions."""

    ids: NDArray[np.int64]
    labels: NDArray[np.int64]
    groups: tuple[GroupInfo, ...]
    chosen: int
    n_motions: int


class FollowerPerception:
    """Stateful per-follower perception: tracks -> segmentation -> u_f, groups -> leader track.

    Per frame: the tracks of the last ``window + 1`` frames are segmented (``config.method``);
    ``u_f`` is estimated from the background tracks' last-step image velocities by (13) (Huber
    IRLS); each moving group yields its centroid, the reference point corrected with the
    :class:`BodyModel`, its mean flow, and the feed-forward (14) at the reference point; the
    leader track associates one group by its Mahalanobis gate and filters ``(x, y, d)``.
    """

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
        cfg = config if config is not None else PerceptionConfig()
        if cfg.method not in METHODS:
            raise PerceptionError(f"config.method={cfg.method!r} must be one of {METHODS}")
        if int(cfg.window) != cfg.window or cfg.window < 2:
            raise PerceptionError(f"config.window={cfg.window!r} must be an integer >= 2")
        self.camera = camera
        self.world = world
        self.robot = robot
        self.config = cfg
        self.leader_start = leader_start
        self.ref_depth = float(world.reference_depth)
        self.r_in_px, self.r_out_px = view_radii(
            camera,
            world.robot_radius,
            world.robot_height,
            cfg.self_mask_margin_px,
            border_px=cfg.lk_win / 2 + 2,
        )
        self._bodies: dict[str, BodyModel] = {}
        # the filter works in calibrated units: metres/second of relative motion map to image
        # velocity through G of (8) at the expected leader position (the start, else the
        # desired one), so the noise levels are given in m/s^2 and m/s and scaled here
        xy_s = self.initial_position()
        if xy_s is None:
            xy_s = polar_to_cartesian(np.array([robot.r_d, robot.alpha_d]))
        G = feedforward_matrix(xy_s, camera.xi, -self.ref_depth)[:, :2]
        g = float(np.linalg.svd(G, compute_uv=False)[0]) if np.all(np.isfinite(G)) else 1.0
        self.params = TrackParams(
            gate_chi2=cfg.gate_chi2,
            lost_after=cfg.lost_after,
            accel_noise=cfg.accel_noise * g,
            init_d_std=cfg.init_d_std * g,
        )
        self.history = TrackHistory(camera, cfg.window)
        self._klt: KLTTracker | None = None
        self.track: LeaderTrack | None = None
        self._t_first: float | None = None
        self.last: FrameDiagnostics | None = None
        self._u_f = np.zeros(2)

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
        if config is None and w.encoding == "features" and w.pixel_noise > 0.0:
            # the scenario states the features' pixel noise: a floor for the thresholds
            config = PerceptionConfig(pixel_noise=max(PerceptionConfig.pixel_noise, w.pixel_noise))
        return cls(cam, w, robot, config, leader_start=leader.start)

    # ------------------------------------------------------------------------------------------
    def body(self, density: str) -> BodyModel:
        """The body model for ``"surface"`` (features) or ``"image"`` (rendered) track densities."""
        if density not in self._bodies:
            body = BodyModel.build(
                self.camera.xi,
                self.camera.mount_height,
                self.world.robot_radius,
                self.world.robot_height,
                density=density,
            )
            if density == "image":
                # KLT corners cluster on a robot's texture: the bearing from the angular
                # extremes (the silhouette is symmetric about the radial plane)
                body = dataclasses.replace(body, bearing="midrange")
            self._bodies[density] = body
        return self._bodies[density]

    def initial_position(self) -> FloatArray | None:
        """Calibrated image of the leader's reference point at the scenario's start poses."""
        if self.leader_start is None:
            return None
        rel = relative_pose(self.leader_start, self.robot.start)
        xy, _ = project(np.array([[rel[0], rel[1], -self.ref_depth]]), self.camera.xi)
        if not np.all(np.isfinite(xy)):
            return None
        return np.asarray(xy[0])

    def reset(self) -> None:
        self.history.clear()
        if self._klt is not None:
            self._klt.reset()
        self.track = None
        self._t_first = None
        self.last = None

    # ------------------------------------------------------------------------------------------
    def process_image(self, image: NDArray[np.uint8], t: float) -> LeaderEstimate:
        """One rendered ``(H, W) uint8`` frame at time ``t`` (KLT tracking)."""
        t0 = time.perf_counter()
        cfg = self.config
        if self._klt is None:
            self._klt = KLTTracker(
                self.camera,
                self.r_in_px,
                self.r_out_px,
                max_tracks=cfg.max_tracks,
                min_distance_px=cfg.min_track_distance_px,
                quality_level=cfg.quality_level,
                lk_win=cfg.lk_win,
                lk_levels=cfg.lk_levels,
                fb_threshold_px=cfg.fb_threshold_px,
            )
        try:
            ids, uv = self._klt.track(image)
        except TrackingError as exc:
            raise PerceptionError(str(exc)) from exc
        return self._process(ids, uv, t, "image", time.perf_counter() - t0)

    def process_features(
        self, ids: NDArray[np.int32], uv: NDArray[np.float32], t: float
    ) -> LeaderEstimate:
        """One ``features`` frame: ``ids (M,)`` stable across frames, ``uv (M, 2)`` pixels."""
        t0 = time.perf_counter()
        i = np.asarray(ids)
        p = np.asarray(uv, dtype=np.float64)
        if i.ndim != 1 or p.shape != (i.shape[0], 2):
            raise PerceptionError(f"ids (M,) and uv (M, 2) expected, got {i.shape}, {p.shape}")
        keep = in_view(p, self.camera, self.r_in_px, self.r_out_px)
        return self._process(i[keep], p[keep], t, "surface", time.perf_counter() - t0)

    # ------------------------------------------------------------------------------------------
    def _process(
        self, ids: NDArray[Any], uv: FloatArray, t: float, density: str, t_track: float
    ) -> LeaderEstimate:
        cfg = self.config
        cam = self.camera
        timings = {"track": t_track}
        if not math.isfinite(t):
            raise PerceptionError(f"t={t!r} must be finite")
        try:
            self.history.push(ids, uv, t)
        except TrackingError as exc:
            raise PerceptionError(str(exc)) from exc
        if self._t_first is None:
            self._t_first = float(t)
        win = self.history.window()
        body = self.body(density)
        sigma = cfg.pixel_noise / cam.focal_px
        n = len(win.ids)
        F = win.n_frames

        # --- segmentation
        ts = time.perf_counter()
        labels = np.zeros(n, dtype=np.int64)
        core = np.ones(n, dtype=bool)
        n_motions = 1 if n else 0
        if F >= 2 and n >= 3:
            try:
                if cfg.method == "paper":
                    seg = segment_paper(win.W)
                else:
                    seg = segment_ground_motion(
                        win.positions,
                        cam.xi,
                        cam.mount_height,
                        noise=sigma,
                        extent=body.extent_at,
                        times=win.times,
                        min_group=cfg.min_group_tracks,
                    )
                labels, n_motions = seg.labels, seg.n_motions
                if seg.core is not None and density == "surface":
                    core = seg.core
            except SegmentationError:
                labels = np.zeros(n, dtype=np.int64)
        timings["segment"] = time.perf_counter() - ts

        # --- ego-motion (13) from the background: the last step (reported, and the filter's
        # control input), and the L-frame image velocities (for d, consistent with the groups')
        te = time.perf_counter()
        L = min(F, cfg.velocity_frames)
        bg = labels == 0
        u_f = self._u_f
        u_mean = u_f
        tl = win.times[F - L :] if F >= 2 else win.times
        tc = tl - tl.mean()
        stt = float(np.sum(tc * tc))
        if F >= 2 and int(bg.sum()) >= 3:
            Pb = win.positions[bg]
            dt_l = float(win.times[-1] - win.times[-2])
            pairs = [((Pb[:, -1, :] - Pb[:, -2, :]) / dt_l, 0.5 * (Pb[:, -1, :] + Pb[:, -2, :]))]
            if L > 2:
                vb = np.einsum("f,nfk->nk", tc, Pb[:, F - L :, :]) / stt
                pairs.append((vb, Pb[:, F - L :, :].mean(axis=1)))
            fits: list[FloatArray] = []
            for flow, mid in pairs:
                try:
                    fits.append(
                        estimate_ego_motion(
                            mid,
                            flow,
                            cam.xi,
                            -cam.mount_height,
                            method="huber",
                            sigma_floor=max(sigma, 1e-6) / dt_l,
                            iterations=3,
                        ).u_f
                    )
                except EgoMotionError:
                    fits.append(self._u_f)
            u_f = fits[0]
            u_mean = fits[-1]
        self._u_f = u_f
        # --- groups: centroid, reference point, mean flow, measured d (14)
        groups: list[GroupInfo] = []
        z_list: list[FloatArray] = []
        r_list: list[FloatArray] = []
        for g in range(1, int(labels.max(initial=0)) + 1):
            m = labels == g
            cnt = int(m.sum())
            if cnt == 0:
                continue
            # features frames: the reference point comes from the group's core (tracks that
            # made the group by themselves), not from ambiguous ground neighbours the growth step
            # added; on rendered frames the grown tracks are mostly the robot's silhouette
            # corners, which the midrange needs
            mc = m & core
            Pg = win.positions[mc] if int(mc.sum()) >= 3 else win.positions[m]  # (cnt', F, 2)
            c = Pg[:, -1, :].mean(axis=0)
            mode = cfg.reference if density == "surface" else cfg.reference_image
            if mode == "midrange":
                refs = body.reference_midrange(np.transpose(Pg[:, F - L :, :], (1, 0, 2)))
            elif mode == "outer":
                refs = body.reference_outer(np.transpose(Pg[:, F - L :, :], (1, 0, 2)))
            else:
                refs = body.reference(Pg[:, F - L :, :].mean(axis=0))
            ref = refs[-1]
            if F >= 2 and stt > 0:
                # per-track image velocities (L-frame slopes); their median is robust to the
                # tracks on the silhouette, which partly follow the background behind it
                vt = np.einsum("f,nfk->nk", tc, Pg[:, F - L :, :]) / stt
                mf = np.median(vt, axis=0)
                if cfg.velocity_from == "reference":
                    v_ref = np.einsum("f,fk->k", tc, refs) / stt
                else:
                    v_ref = body.velocity(c, mf)[0]
            else:
                v_ref = np.zeros(2)
                mf = np.zeros(2)
            Hl = interaction_matrix(refs.mean(axis=0), cam.xi, -self.ref_depth)
            d = v_ref - Hl @ u_mean
            c_all = win.positions[m, -1, :].mean(axis=0)
            groups.append(GroupInfo(g, cnt, c_all, to_polar(c_all), ref, mf, d))
            # measurement noise: the reference point of one frame has about the pixel noise
            # (two extreme tracks) plus a model allowance; its L-frame slope is the velocity
            # (two extreme tracks) plus the expected inset of the extremes of cnt tracks spread
            # over the robot's image (~ extent / (cnt + 1)) plus a model allowance
            inset = float(body.extent_at(np.hypot(ref[0], ref[1]))) / (cnt + 1)
            bias_px = cfg.reference_bias_px if density == "surface" else cfg.image_bias_px
            var_p = sigma**2 + inset**2 + (bias_px / cam.focal_px) ** 2
            var_d = 2.0 * sigma**2 / max(stt, 1e-12) + (0.1 * float(np.linalg.norm(d))) ** 2
            var_d += (0.02 * float(np.linalg.norm(Hl @ u_mean))) ** 2
            z_list.append(np.concatenate([ref, d]))
            r_list.append(np.diag([var_p, var_p, var_d, var_d]))
        timings["ego"] = time.perf_counter() - te

        # --- leader track
        tf = time.perf_counter()
        chosen = -1
        ok = False
        if self.track is None:
            xy0 = self.initial_position()
            if xy0 is not None:
                self.track = LeaderTrack(xy0, self._t_first, self.params)
            elif groups:
                want = polar_to_cartesian(np.array([self.robot.r_d, self.robot.alpha_d]))
                k0 = int(np.argmin([np.linalg.norm(gr.reference - want) for gr in groups]))
                self.track = LeaderTrack(groups[k0].reference, t, self.params, groups[k0].d)
        if self.track is not None and self.track.lost and cfg.reacquire and groups:
            want = polar_to_cartesian(np.array([self.robot.r_d, self.robot.alpha_d]))
            k0 = int(np.argmin([np.linalg.norm(gr.reference - want) for gr in groups]))
            self.track.reset(groups[k0].reference, t, groups[k0].d)
        if self.track is not None:
            static = (
                F >= 2
                and int(bg.sum()) >= 3
                and not groups
                and abs(float(u_f[0])) < cfg.static_speed
                and abs(float(u_f[1])) < cfg.static_speed
            )
            if t > self.track.t and static:
                # nothing moves: no evidence about the leader either way (it stands still)
                self.track.hold(t)
            elif t > self.track.t:
                Hx = interaction_matrix(self.track.xy, cam.xi, -self.ref_depth)
                ego_rate = Hx @ u_f
                Z = np.array(z_list).reshape(-1, 4)
                R = np.array(r_list).reshape(-1, 4, 4)
                res = self.track.step(t, ego_rate, Z, R, [gr.n_tracks for gr in groups])
                chosen, ok = res.chosen, res.ok
            xy = self.track.xy
            d = self.track.d
            lost = self.track.lost
        else:
            xy = np.full(2, np.nan)
            d = np.zeros(2)
            lost = self._t_first is not None and t - self._t_first > cfg.lost_after
        timings["filter"] = time.perf_counter() - tf
        timings["total"] = sum(timings.values())
        self.last = FrameDiagnostics(win.ids, labels, tuple(groups), chosen, n_motions)
        polar = to_polar(xy) if np.all(np.isfinite(xy)) else np.full(2, np.nan)
        d_polar = feedforward_polar(xy, d) if np.all(np.isfinite(xy)) else np.full(2, np.nan)
        return LeaderEstimate(
            t=float(t),
            ok=bool(ok and not lost),
            lost=bool(lost),
            xy=np.asarray(xy, dtype=np.float64),
            polar=np.asarray(polar, dtype=np.float64),
            d=np.asarray(d, dtype=np.float64),
            d_polar=np.asarray(d_polar, dtype=np.float64),
            u_f=np.asarray(u_f, dtype=np.float64).copy(),
            n_tracks=int(n),
            n_groups=len(groups),
            timings=timings,
        )
