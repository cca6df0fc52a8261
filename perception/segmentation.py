"""Multi-frame motion segmentation (Section II-B of the paper), two methods behind one interface.

Input format (see ``docs/segmentation.md``): either

* a **trajectory array** ``tracks (n, F, 2)``: the image position of each of n tracks in F >= 2
  frames (frame 0 is the window's first frame), or
* a **flow matrix** ``W (n, 2m)`` as in (4): row i is ``[x_i1 - x_i0, y_i1 - y_i0, ...,
  x_im - x_i0, y_im - y_i0]``, the flows of track i in frames 1..m relative to frame 0 (with
  ``positions (n, 2)``, the frame-0 positions, where a method needs them),

plus ``dim``, the dimension of one motion's flow subspace (5 for planar motion seen by a central
panoramic camera, (4)-(5); 4 for affine cameras in the Hopkins155 convention, etc.).

Methods (both return one label per track and the number of motions, background = label 0):

* ``"paper"`` -- the **baseline**, exactly as the paper describes it: the leading singular vector
  of W, thresholded (tracks of one motion share nearly equal entries), and the largest group is
  the background. It needs no camera. It fails when motions share subspace directions, when a
  moving object's flows are small (steady formation flight: the leader still in the image), and
  when the entries of different motions overlap.
* ``"robust"`` -- with a camera (``xi`` and the ground depth given, positions in calibrated
  coordinates): a RANSAC + IRLS registration of the ground plane over the whole window (ground
  tracks obey the drift-free model: their ground points move by one planar rigid motion per frame,
  3 unknowns per frame over F frames, the finite-motion form of flow = H(x, y) u_f with d = 0),
  a per-track test of the residual motion that the camera's own motion does not explain (its
  linear trend over the window, so that a leader standing still in the image is found), then the
  moving tracks are grouped into objects by spatial proximity (the image size of a robot) and
  similar flow, so the number of moving objects is estimated, not given. Without a camera it
  falls back to sequential robust subspace fitting (LMedS/RANSAC of ``dim``-dimensional
  subspaces, the largest first), which estimates k too but, like every subspace method, cannot
  tell a still object from the background (a zero row lies in every subspace).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "METHODS",
    "GroundMotion",
    "Segmentation",
    "SegmentationError",
    "flow_matrix",
    "misclassification_rate",
    "segment",
    "segment_ground_motion",
    "segment_paper",
    "segment_subspaces",
]

METHODS = ("paper", "robust")


class SegmentationError(ValueError):
    """Malformed segmentation input (shapes, non-finite values, too few frames)."""


@dataclass(frozen=True)
class GroundMotion:
    """The camera's motion over the window as registered from the ground tracks.

    Attributes:
        rotation: ``(F,)`` angle of the planar rigid motion mapping frame-0 ground coordinates to
            frame j ground coordinates (camera frame j): ``Q_j = R(rotation_j) Q_0 + shift_j``.
        shift: ``(F, 2)`` its translation (m).
        residual: ``(n,)`` unexplained image motion of each track over the window (calibrated).
        rms: ``(n,)`` detrended rms residual of each track (calibrated).
        sigma: estimated per-coordinate tracking noise (calibrated).
        threshold: the residual-motion threshold used (calibrated).
    """

    rotation: FloatArray
    shift: FloatArray
    residual: FloatArray
    rms: FloatArray
    sigma: float
    threshold: float


@dataclass(frozen=True)
class Segmentation:
    """One label per track: 0 = background (the ground / the largest motion), 1..k-1 the moving
    groups by decreasing size. ``n_motions = k`` counts the background. ``core`` (robust method
    with a camera): the tracks that made a group by themselves, before the growth step added
    ambiguous neighbours (the pipeline takes a group's reference point from its core)."""

    labels: IntArray
    n_motions: int
    method: str
    ground: GroundMotion | None = None
    core: NDArray[np.bool_] | None = None


# ----------------------------------------------------------------------------------------------
# input handling


def flow_matrix(tracks: ArrayLike) -> FloatArray:
    """Trajectories ``(n, F, 2)`` -> flow matrix ``W (n, 2(F-1))`` of (4), flows relative to
    frame 0, columns ``x_1, y_1, ..., x_m, y_m``."""
    T = np.asarray(tracks, dtype=np.float64)
    if T.ndim != 3 or T.shape[2] != 2 or T.shape[1] < 2:
        raise SegmentationError(f"tracks must be (n, F >= 2, 2), got {T.shape}")
    return np.asarray((T[:, 1:, :] - T[:, :1, :]).reshape(T.shape[0], -1))


def _check_tracks(tracks: ArrayLike) -> FloatArray:
    T = np.asarray(tracks, dtype=np.float64)
    if T.ndim != 3 or T.shape[2] != 2 or T.shape[1] < 2:
        raise SegmentationError(f"tracks must be (n, F >= 2, 2), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise SegmentationError("tracks contain non-finite values")
    return T


def _check_W(W: ArrayLike) -> FloatArray:
    A = np.asarray(W, dtype=np.float64)
    if A.ndim != 2 or A.shape[1] < 2 or A.shape[1] % 2:
        raise SegmentationError(f"W must be (n, 2m) with m >= 1, got {A.shape}")
    if not np.all(np.isfinite(A)):
        raise SegmentationError("W contains non-finite values")
    return A


def _relabel_by_size(labels: IntArray, background: int | None = None) -> tuple[IntArray, int]:
    """Relabel so that 0 is ``background`` (default: the largest group), then by size."""
    uniq, counts = np.unique(labels, return_counts=True)
    order = list(uniq[np.argsort(-counts, kind="stable")])
    if background is not None and background in order:
        order.remove(background)
        order.insert(0, background)
    mapping = {int(u): i for i, u in enumerate(order)}
    out = np.array([mapping[int(v)] for v in labels], dtype=np.int64)
    return out, len(order)


# ----------------------------------------------------------------------------------------------
# the paper's method (baseline)


def segment_paper(W: ArrayLike, *, gap: float = 0.1, max_motions: int = 8) -> Segmentation:
    """The paper's segmentation (Section II-B), the baseline: threshold the leading singular
    vector ``v`` of W (``W = U S V^T``; ``v`` is the first column of U, one entry per track).
    Entries are sorted and cut wherever two consecutive entries differ by more than ``gap`` times
    the range of ``v`` (at most ``max_motions - 1`` cuts, the largest gaps); the largest group is
    the background."""
    A = _check_W(W)
    n = A.shape[0]
    if n == 0:
        return Segmentation(np.zeros(0, dtype=np.int64), 0, "paper")
    U, _, _ = np.linalg.svd(A, full_matrices=False)
    v = U[:, 0]
    order = np.argsort(v, kind="stable")
    sv = v[order]
    rng_v = float(sv[-1] - sv[0])
    labels = np.zeros(n, dtype=np.int64)
    if n > 1 and rng_v > 0.0:
        gaps = np.diff(sv)
        cand = np.flatnonzero(gaps > gap * rng_v)
        if len(cand) > max_motions - 1:
            cand = np.sort(cand[np.argsort(-gaps[cand])[: max_motions - 1]])
        seg = np.zeros(n, dtype=np.int64)
        seg[cand + 1] = 1
        labels[order] = np.cumsum(seg)
    out, k = _relabel_by_size(labels)
    return Segmentation(out, k, "paper")


# ----------------------------------------------------------------------------------------------
# robust method, generic form: sequential robust subspace fitting


def segment_subspaces(
    W: ArrayLike,
    dim: int,
    *,
    noise: float | None = None,
    min_group: int | None = None,
    max_motions: int = 8,
    hypotheses: int = 200,
    rng: np.random.Generator | None = None,
) -> Segmentation:
    """Sequential robust subspace fitting on a generic flow matrix ``W (n, 2m)``.

    The largest ``dim``-dimensional linear subspace of the rows is found by LMedS over random
    ``dim``-row samples (the background is the largest motion), refitted by SVD on its inliers,
    removed; repeated on the rest until fewer than ``min_group`` rows remain or no subspace has
    ``min_group`` inliers. The inlier threshold is ``3 sigma`` of the residual norm, with the
    per-entry noise ``sigma`` given or estimated from the first LMedS median. Rows left over are
    assigned to the subspace they fit best. k is estimated, not given."""
    A = _check_W(W)
    n, c = A.shape
    if not 1 <= dim < c:
        raise SegmentationError(f"dim={dim} must be in [1, {c - 1}] for W with {c} columns")
    gen = rng if rng is not None else np.random.default_rng(0)
    mg = max(dim + 1, 3) if min_group is None else int(min_group)
    labels = np.full(n, -1, dtype=np.int64)
    bases: list[FloatArray] = []
    remaining = np.arange(n)
    sigma = noise
    dof = c - dim
    while len(remaining) >= mg and len(bases) < max_motions:
        X = A[remaining]
        best_cost, best_res = math.inf, None
        for _ in range(hypotheses):
            idx = gen.choice(len(remaining), size=min(dim, len(remaining)), replace=False)
            Q, _ = np.linalg.qr(X[idx].T)
            res = np.linalg.norm(X - (X @ Q) @ Q.T, axis=1)
            cost = float(np.median(res))
            if cost < best_cost:
                best_cost, best_res = cost, res
        if best_res is None:
            break
        if sigma is None:
            # median of a chi(dof) norm of N(0, sigma^2) entries is ~ sigma sqrt(dof - 2/3)
            sigma = max(best_cost / math.sqrt(max(dof - 2.0 / 3.0, 1e-3)), 1e-12)
        thr = 3.0 * sigma * math.sqrt(dof)
        inl = best_res <= thr
        for _ in range(3):
            if inl.sum() < dim:
                break
            _, _, Vt = np.linalg.svd(X[inl], full_matrices=False)
            B = Vt[:dim].T
            res = np.linalg.norm(X - (X @ B) @ B.T, axis=1)
            inl = res <= thr
        if inl.sum() < mg:
            break
        _, _, Vt = np.linalg.svd(X[inl], full_matrices=False)
        bases.append(Vt[:dim].T)
        labels[remaining[inl]] = len(bases) - 1
        remaining = remaining[~inl]
    if not bases:
        return Segmentation(np.zeros(n, dtype=np.int64), 1, "robust")
    left = labels < 0
    if np.any(left):
        X = A[left]
        res = np.stack([np.linalg.norm(X - (X @ B) @ B.T, axis=1) for B in bases], axis=1)
        labels[left] = np.argmin(res, axis=1)
    out, k = _relabel_by_size(labels, background=0)
    return Segmentation(out, k, "robust")


# ----------------------------------------------------------------------------------------------
# robust method with the camera: ground-plane registration + grouping


ComplexArray = NDArray[np.complex128]


def _lift_ground(p: ComplexArray, xi: float, h: float) -> tuple[ComplexArray, NDArray[np.bool_]]:
    """Calibrated points as complex ``x + iy`` (any shape) -> ground ``X + iY`` at depth ``h``
    (camera frame), and whether the ray meets the ground (below the horizon)."""
    r2 = p.real * p.real + p.imag * p.imag
    s = np.sqrt(1.0 + (1.0 - xi * xi) * r2)
    z = (-1.0 + xi * xi * r2) / (1.0 + xi * s)  # (1)
    ok = z < -1e-9
    lam = np.where(ok, -h / np.where(ok, z, -1.0), 0.0)
    return p * lam, ok


def _project_ground(G: ComplexArray, xi: float, h: float) -> ComplexArray:
    """Ground ``X + iY`` at depth ``h`` -> calibrated ``x + iy`` by (2)."""
    lam = h + xi * np.sqrt(G.real * G.real + G.imag * G.imag + h * h)
    return np.asarray(G / lam)


def _ground_weight(G: ComplexArray, xi: float, h: float) -> FloatArray:
    """Squared image/ground scale ``(dr/dD)^2``: the inverse variance (up to the pixel noise) of a
    lifted ground point, so far points count less in the registration."""
    s = np.sqrt(G.real * G.real + G.imag * G.imag + h * h)
    drdD = (h + xi * h * h / s) / (h + xi * s) ** 2
    return np.asarray(drdD * drdD)


def _kabsch2d(
    src: ComplexArray, dst: ComplexArray, w: FloatArray
) -> tuple[ComplexArray, ComplexArray]:
    """Weighted planar rigid fits ``dst_j ~ e_j src + b_j`` (``|e_j| = 1``), in complex form.

    ``src (n,)``, ``dst (F, n)``, ``w (n,)`` -> ``e (F,)``, ``b (F,)``."""
    # elementwise products and sums (no BLAS: mixed complex/real matrix products are slow paths)
    ws = max(float(w.sum()), 1e-300)
    cs = complex(np.sum(w * src)) / ws
    cd = np.sum(dst * w[None, :], axis=1) / ws
    cross = np.sum((dst - cd[:, None]) * (w * np.conj(src - cs))[None, :], axis=1)
    mag = np.abs(cross)
    e = np.where(mag > 0.0, cross / np.where(mag > 0.0, mag, 1.0), 1.0 + 0.0j)
    return e, cd - e * cs


def _links(
    P: FloatArray,
    D: FloatArray,
    ext: FloatArray,
    tol: FloatArray,
    frac: float,
    sigma: float,
) -> tuple[IntArray, IntArray]:
    """Pairs ``(i, j)`` of tracks closer than ``frac`` of a robot's image size whose flows over
    the window (``D (k, F-1, 2)``) differ by at most ``tol`` of their magnitude (plus noise)."""
    dist2 = np.sum((P[:, None, :] - P[None, :, :]) ** 2, axis=-1)
    s_thr = frac * np.maximum(ext[:, None], ext[None, :]) + 3.0 * sigma
    ii, jj = np.nonzero(np.triu(dist2 <= s_thr * s_thr, k=1))
    Dn = np.linalg.norm(D, axis=-1)
    dd = D[ii] - D[jj]
    diff = np.mean(np.sqrt(np.sum(dd * dd, axis=-1)), axis=-1)
    mag = np.mean(np.maximum(Dn[ii], Dn[jj]), axis=-1)
    sel = diff <= np.maximum(tol[ii], tol[jj]) * mag + 4.0 * sigma
    return ii[sel], jj[sel]


def _components(n: int, ii: IntArray, jj: IntArray) -> tuple[int, IntArray]:
    g = csr_matrix((np.ones(len(ii)), (ii, jj)), shape=(n, n))
    nc, comp = connected_components(g, directed=False)
    return int(nc), np.asarray(comp, dtype=np.int64)


def _group_moving(
    T: FloatArray,
    ZT: ComplexArray,
    r: ComplexArray,
    slope: ComplexArray,
    resid_motion: FloatArray,
    rms: FloatArray,
    valid: NDArray[np.bool_],
    span: float,
    kappa: float,
    sigma: float,
    sig_t: FloatArray,
    rms_thr_t: FloatArray,
    F: int,
    extent: Callable[[FloatArray], FloatArray] | float,
    motion_tolerance: Callable[[FloatArray], FloatArray] | float,
    link_fraction: float,
    min_group: int,
) -> tuple[IntArray, NDArray[np.bool_]]:
    """Labels ``(n,)``: 0 background, 1.. objects by decreasing size; and the core mask (tracks
    in an object before step 3).

    1. *Seeds*: tracks the ground model clearly does not explain (99.9% test) are linked by
       spatial proximity (``link_fraction`` of a robot's image size) and similar flow; each
       component with ``min_group`` tracks whose mean residual motion is significant is an
       object.
    2. *Weak objects*: tracks that pass only a 95% test (a robot almost still in the image
       under steady formation flight, at high noise) form objects among themselves only with a
       tighter link distance and a group-level significance test; scattered false candidates on
       the ground neither form objects nor bridge two robots (they are never linked to seeds).
    3. *Growth*: a remaining track near an object joins it when the object's motion (one affine
       map per frame fitted to its members, or their median flow for small objects) explains its
       motion over the window better than the ground model (likelihood ratio).
    """
    n = T.shape[0]
    labels = np.zeros(n, dtype=np.int64)
    r_last = np.hypot(T[:, -1, 0], T[:, -1, 1])
    ext_all = (
        np.asarray(extent(r_last), dtype=np.float64)
        if callable(extent)
        else np.full(n, float(extent))
    )
    tol_all = (
        np.asarray(motion_tolerance(r_last), dtype=np.float64)
        if callable(motion_tolerance)
        else np.full(n, float(motion_tolerance))
    )
    # per-track noise sig_t (radial bands), its rms threshold rms_thr_t
    strong = ((resid_motion > 3.72 * kappa * sig_t) | (rms > rms_thr_t)) & valid
    weak = (resid_motion > 2.45 * kappa * sig_t) & valid & ~strong
    rms_fac = math.sqrt(2.0 * max(F - 2, 1) / F)
    nxt = 1
    groups: list[IntArray] = []
    for cand, frac, z in ((strong, link_fraction, 3.72), (weak, 0.5 * link_fraction, 4.5)):
        mv = np.flatnonzero(cand & (labels == 0))
        if len(mv) < min_group:
            continue
        D = T[mv, 1:, :] - T[mv, :1, :]
        ii, jj = _links(T[mv, -1, :], D, ext_all[mv], tol_all[mv], frac, sigma)
        nc, comp = _components(len(mv), ii, jj)
        sizes = np.bincount(comp, minlength=nc)
        sl = np.zeros(nc, dtype=np.complex128)
        np.add.at(sl, comp, slope[mv])
        mean_slope = np.abs(sl) / np.maximum(sizes, 1) * span
        rc = np.zeros(nc)
        np.add.at(rc, comp, rms[mv] ** 2)
        rc = np.sqrt(rc / np.maximum(sizes, 1))
        sg = np.zeros(nc)
        np.add.at(sg, comp, sig_t[mv])
        sg = sg / np.maximum(sizes, 1)
        root = np.sqrt(np.maximum(sizes, 1))
        significant = (mean_slope > z * kappa * sg / root) | (
            rc > sg * rms_fac * (1.0 + 3.0 / (root * math.sqrt(max(F - 2, 1))))
        )
        for c in np.flatnonzero((sizes >= min_group) & significant):
            groups.append(mv[comp == c])
            labels[mv[comp == c]] = nxt
            nxt += 1
    if not groups:
        return labels, labels > 0
    Zc = ZT - ZT.mean(axis=0, keepdims=True)

    def median_flow(mem: IntArray) -> ComplexArray:
        return np.asarray(
            np.median(Zc[:, mem].real, axis=1) + 1j * np.median(Zc[:, mem].imag, axis=1)
        )

    # merge fragments: objects whose centroids are within half a robot's image size and whose
    # median flows agree (a robot split by a tight link distance)
    merged = True
    while merged and len(groups) > 1:
        merged = False
        cens = np.array([T[m, -1, :].mean(axis=0) for m in groups])
        meds = [median_flow(m) for m in groups]
        for a_i in range(len(groups)):
            for b_i in range(a_i + 1, len(groups)):
                ea = float(np.max(ext_all[groups[a_i]]))
                eb = float(np.max(ext_all[groups[b_i]]))
                if np.linalg.norm(cens[a_i] - cens[b_i]) > 0.5 * max(ea, eb) + 3.0 * sigma:
                    continue
                dm = float(np.mean(np.abs(meds[a_i] - meds[b_i])))
                mag = float(max(np.mean(np.abs(meds[a_i])), np.mean(np.abs(meds[b_i]))))
                tol = float(max(np.max(tol_all[groups[a_i]]), np.max(tol_all[groups[b_i]])))
                if dm <= tol * mag + 4.0 * sigma:
                    groups[a_i] = np.concatenate([groups[a_i], groups[b_i]])
                    del groups[b_i]
                    merged = True
                    break
            if merged:
                break
    labels[:] = 0
    for g, mem in enumerate(groups, start=1):
        labels[mem] = g
    nxt = len(groups) + 1
    core = labels > 0
    # growth by likelihood ratio: object median flow vs the ground model
    rg = r - r.mean(axis=0, keepdims=True)
    ss_ground = np.sum(rg.real**2 + rg.imag**2, axis=0)
    free = np.flatnonzero((labels == 0) & valid)
    for g, mem in enumerate(groups, start=1):
        if len(free) == 0:
            break
        # candidates: free tracks within half a robot's image size of a member
        reach = 0.5 * float(np.max(ext_all[mem])) + 3.0 * sigma
        dmin = np.min(np.sum((T[free, -1, None, :] - T[None, mem, -1, :]) ** 2, axis=-1), axis=1)
        near = free[dmin <= reach * reach]
        if len(near) == 0:
            continue
        if len(mem) >= 6:
            # the object's motion as one affine map per frame of the tracks' mean positions
            # (points of one robot move nearly affinely: their height, hence their parallax,
            # goes with their image radius), fitted to the members by least squares
            Tm = T[mem]
            X = np.concatenate([Tm.mean(axis=1), np.ones((len(mem), 1))], axis=1)
            Pm, *_ = np.linalg.lstsq(X, Tm.reshape(len(mem), -1), rcond=None)
            Xc = np.concatenate([T[near].mean(axis=1), np.ones((len(near), 1))], axis=1)
            dg2 = T[near].reshape(len(near), -1) - Xc @ Pm
            ss_group = np.sum(dg2 * dg2, axis=1)
        else:
            med = median_flow(mem)
            dg = Zc[:, near] - med[:, None]
            ss_group = np.sum(dg.real**2 + dg.imag**2, axis=0)
        # prior odds of 20:1 that a track inside an object's image reach is on it
        join = near[ss_group < ss_ground[near] + 2.0 * sig_t[near] ** 2 * math.log(20.0)]
        labels[join] = g
        free = np.setdiff1d(free, join, assume_unique=True)
    # relabel by decreasing size
    sizes = np.bincount(labels, minlength=nxt)
    order = np.argsort(-sizes[1:], kind="stable") + 1
    remap = np.zeros(nxt, dtype=np.int64)
    out = 1
    for g in order:
        if sizes[g] > 0:
            remap[g] = out
            out += 1
    return remap[labels], core


def segment_ground_motion(
    tracks: ArrayLike,
    xi: float,
    ground_depth: float,
    *,
    noise: float,
    extent: Callable[[FloatArray], FloatArray] | float,
    times: ArrayLike | None = None,
    min_group: int = 3,
    motion_tolerance: Callable[[FloatArray], FloatArray] | float = 0.35,
    link_fraction: float = 0.5,
    hypotheses: int = 64,
    rng: np.random.Generator | None = None,
) -> Segmentation:
    """The robust method with a known camera (see the module docstring).

    Args:
        tracks: ``(n, F, 2)`` calibrated positions, frame 0 first.
        xi: mirror parameter; ground_depth: ``mount_height`` (> 0).
        noise: expected tracking noise per coordinate (calibrated, 1 sigma); a floor for the
            noise estimated from the ground residuals.
        extent: image size (calibrated) of one robot: a constant, or a function of the image
            radius ``(N,) -> (N,)``; moving tracks closer than that with similar flow are one
            object.
        times: ``(F,)`` frame times (default: equally spaced).
        min_group: smallest group of moving tracks that is an object (smaller -> background).
        motion_tolerance: relative flow difference tolerated inside one object, a constant or a
            function of the image radius (points of one robot at different heights move
            differently: ~25% at xi = 1, 60% for a perspective camera looking down; see
            ``BodyModel.flow_spread``; add a margin for the robot's own rotation).
        link_fraction: two moving tracks are linked when closer than this fraction of the
            robot's image size (single linkage: neighbours on one robot are much closer).
    """
    T = _check_tracks(tracks)
    n, F, _ = T.shape
    if not ground_depth > 0.0:
        raise SegmentationError(f"ground_depth={ground_depth!r} must be > 0")
    if n == 0:
        return Segmentation(np.zeros(0, dtype=np.int64), 0, "robust")
    tau = np.arange(F, dtype=np.float64) if times is None else np.asarray(times, np.float64)
    if tau.shape != (F,):
        raise SegmentationError(f"times must be ({F},), got {tau.shape}")
    tau = tau - tau.mean()
    span = float(tau[-1] - tau[0])
    if not span > 0.0:
        raise SegmentationError("times must increase over the window")
    gen = rng if rng is not None else np.random.default_rng(0)
    h = float(ground_depth)
    sig_floor = max(float(noise), 1e-6)

    Z = T[..., 0] + 1j * T[..., 1]  # (n, F) complex calibrated positions
    Gall, ok = _lift_ground(Z, xi, h)  # (n, F)
    valid: NDArray[np.bool_] = np.asarray(ok.all(axis=1))
    Gall = np.where(valid[:, None], Gall, 0.0)
    GT = np.ascontiguousarray(Gall.T)  # (F, n)
    ZT = np.ascontiguousarray(Z.T)
    G0 = Gall[:, 0]
    wt = _ground_weight(G0, xi, h) * valid

    # --- RANSAC on the last frame: two-point planar rigid hypotheses, MSAC cost in the image
    last = GT[-1]
    cand = np.flatnonzero(valid)
    inl = valid.copy()
    thr0 = 4.0 * math.sqrt(2.0) * sig_floor
    if len(cand) >= 2:
        i1 = gen.choice(cand, size=hypotheses)
        i2 = gen.choice(cand, size=hypotheses)
        keep = i1 != i2
        i1, i2 = i1[keep], i2[keep]
        if len(i1):
            da = G0[i2] - G0[i1]
            dq = last[i2] - last[i1]
            e = (dq / np.maximum(np.abs(dq), 1e-300)) / (da / np.maximum(np.abs(da), 1e-300))
            b = last[i1] - e * G0[i1]
            img = _project_ground(e[:, None] * G0[None, :] + b[:, None], xi, h)  # (K, n)
            dz = img - ZT[-1][None, :]
            res2 = dz.real * dz.real + dz.imag * dz.imag
            cost = np.minimum(res2, thr0 * thr0) + (~valid)[None, :] * thr0 * thr0
            best = int(np.argmin(cost.sum(axis=1)))
            inl = (res2[best] <= thr0 * thr0) & valid
            if inl.sum() < 0.3 * len(cand):
                # the noise is larger than assumed: least quantile of squares (the background
                # holds at least 40% of the tracks), its residual sets the noise scale
                q = np.quantile(np.where(valid[None, :], res2, np.inf), 0.4, axis=1)
                best = int(np.argmin(q))
                # 40% quantile of |r| for a 2-D N(0, 2 sigma^2) residual: 1.011 sqrt(2) sigma
                sig0 = math.sqrt(float(q[best])) / (1.011 * math.sqrt(2.0))
                thr1 = 4.0 * math.sqrt(2.0) * max(sig_floor, sig0)
                inl = (res2[best] <= thr1 * thr1) & valid
            if inl.sum() < 2:
                inl = valid.copy()

    # --- refine: per-frame weighted Kabsch, per-track ground point, residual trend test
    src = G0
    sigma = sig_floor
    thr = 0.0
    sig_t = np.full(n, sigma)
    rms_thr_t = np.full(n, math.inf)
    r_last = np.hypot(T[:, -1, 0], T[:, -1, 1])
    moving = ~valid
    resid_motion = np.zeros(n)
    rms = np.zeros(n)
    e_f = np.ones(F, dtype=np.complex128)
    b_f = np.zeros(F, dtype=np.complex128)
    tt = float(np.sum(tau * tau))
    kappa = span / math.sqrt(tt)
    for _ in range(3):
        e_f, b_f = _kabsch2d(src, GT, wt * inl)
        # back-map every frame's lifted point to frame-0 ground coordinates and average
        back = (GT - b_f[:, None]) * np.conj(e_f)[:, None]  # (F, n)
        src = np.where(valid, back.mean(axis=0), G0)
        r = ZT - _project_ground(e_f[:, None] * src[None, :] + b_f[:, None], xi, h)  # (F, n)
        slope = np.sum(tau[:, None] * r, axis=0) / tt  # (n,) complex (no mixed BLAS)
        resid_motion = np.abs(slope) * span
        detr = r - tau[:, None] * slope[None, :] - r.mean(axis=0, keepdims=True)
        rms = np.sqrt(np.mean(detr.real * detr.real + detr.imag * detr.imag, axis=0))
        if F >= 4 and inl.sum() >= 5:
            # E[rms^2] = 2 sigma^2 (F - 2) / F for pure noise (mean and trend removed)
            fac = math.sqrt(2.0 * (F - 2) / F)
            sigma = max(float(np.median(rms[inl])) / fac, sig_floor)
            # tracking noise grows towards the horizon (minified texture): a per-track noise
            # from the median detrended rms of every valid track in its radial band (a moving
            # object is a minority of an annulus)
            sig_t = np.full(n, sigma)
            vr = r_last[valid]
            if len(vr) >= 40:
                edges = np.quantile(vr, [0.25, 0.5, 0.75])
                band = np.searchsorted(edges, r_last)
                for b_i in range(4):
                    m_b = valid & (band == b_i)
                    if m_b.sum() >= 10:
                        sig_t[band == b_i] = max(float(np.median(rms[m_b])) / fac, sig_floor)
        else:
            sig_t = np.full(n, sigma)
        # Rayleigh 99.9% quantile of the trend's norm
        thr_t = 3.72 * kappa * sig_t
        thr = 3.72 * kappa * sigma
        rms_thr_t = 4.0 * sig_t * math.sqrt(2.0 * max(F - 2, 1) / F) + 1e-12
        if F < 4:
            rms_thr_t = np.full(n, math.inf)
        moving = (resid_motion > thr_t) | (rms > rms_thr_t) | ~valid
        new_inl = ~moving
        if new_inl.sum() < 2 or np.array_equal(new_inl, inl):
            inl = new_inl if new_inl.sum() >= 2 else inl
            break
        inl = new_inl
    th = np.angle(e_f)
    bb = np.stack([b_f.real, b_f.imag], axis=1)
    ground = GroundMotion(th, bb, resid_motion, rms, float(sigma), float(thr))

    # --- group the moving tracks into objects (see _group_moving)
    labels, core = _group_moving(
        T,
        ZT,
        r,
        slope,
        resid_motion,
        rms,
        valid,
        span,
        kappa,
        sigma,
        sig_t,
        rms_thr_t,
        F,
        extent,
        motion_tolerance,
        link_fraction,
        min_group,
    )
    k = int(labels.max(initial=0)) + 1
    return Segmentation(labels, k, "robust", ground, core)


# ----------------------------------------------------------------------------------------------
# one entry point


def segment(
    data: ArrayLike,
    dim: int = 5,
    *,
    method: str = "robust",
    xi: float | None = None,
    ground_depth: float | None = None,
    noise: float | None = None,
    extent: Callable[[FloatArray], FloatArray] | float | None = None,
    times: ArrayLike | None = None,
    min_group: int = 3,
    rng: np.random.Generator | None = None,
) -> Segmentation:
    """Segment multi-frame motion data into motions (see the module docstring for the format).

    Args:
        data: trajectories ``(n, F, 2)`` or a flow matrix ``(n, 2m)``.
        dim: dimension of one motion's flow subspace (5 here, (4)-(5)).
        method: ``"paper"`` (baseline) or ``"robust"``.
        xi, ground_depth: the camera; with both (and trajectories in calibrated coordinates) the
            robust method registers the ground plane; otherwise it fits subspaces.
        noise: tracking noise per coordinate (data units, 1 sigma); estimated if None.
        extent: image size of one moving object (data units) for grouping (camera path;
            default: 10% of the image radius spread of the data).
        times: ``(F,)`` frame times for trajectories (default equally spaced).
    Returns:
        :class:`Segmentation` with labels ``(n,)`` (0 = background) and the number of motions.
    """
    if method not in METHODS:
        raise SegmentationError(f"method={method!r} must be one of {', '.join(METHODS)}")
    arr = np.asarray(data, dtype=np.float64)
    if arr.ndim == 3:
        W = flow_matrix(_check_tracks(arr))
    elif arr.ndim == 2:
        W = _check_W(arr)
    else:
        raise SegmentationError(
            f"data must be (n, F, 2) trajectories or (n, 2m) W, got {arr.shape}"
        )
    if method == "paper":
        return segment_paper(W)
    if arr.ndim == 3 and xi is not None and ground_depth is not None:
        if extent is None:
            spread = float(np.ptp(arr[:, -1, :], axis=0).max()) if len(arr) else 1.0
            extent = 0.1 * spread
        return segment_ground_motion(
            arr,
            xi,
            ground_depth,
            noise=noise if noise is not None else 1e-3,
            extent=extent,
            times=times,
            min_group=min_group,
            rng=rng,
        )
    return segment_subspaces(W, dim, noise=noise, min_group=min_group, rng=rng)


def misclassification_rate(pred: ArrayLike, truth: ArrayLike) -> float:
    """Fraction of tracks whose label differs from the truth after the best one-to-one matching
    of predicted to true labels (Hungarian method, scipy's linear_sum_assignment)."""
    from scipy.optimize import linear_sum_assignment

    p = np.asarray(pred).ravel()
    t = np.asarray(truth).ravel()
    if p.shape != t.shape:
        raise SegmentationError(f"pred {p.shape} and truth {t.shape} differ in shape")
    if p.size == 0:
        return 0.0
    pu, pi = np.unique(p, return_inverse=True)
    tu, ti = np.unique(t, return_inverse=True)
    C = np.zeros((len(pu), len(tu)), dtype=np.int64)
    np.add.at(C, (pi, ti), 1)
    r, c = linear_sum_assignment(-C)
    return 1.0 - float(C[r, c].sum()) / p.size
