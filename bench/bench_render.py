"""Rendering benchmark: ms per frame by image size, robot count, labels on/off, OpenCV threads.

Run: ``.venv/bin/python -m bench.bench_render`` (about a minute). Options: ``--frames``,
``--sizes``, ``--robots``, ``--xi``, ``--threads`` (OpenCV thread counts to try, 0 = OpenCV's
default), ``--rounds`` (the rows of one size are measured in interleaved rounds, so a burst of
load from other jobs hits every row alike).

"robots" counts the *other* robots in view of the viewer (the viewer itself is not drawn), all
placed 0.5-2.5 m away at spread bearings; every frame the viewer and the robots move (new
poses), as in a run. The features encoding (``FeatureWorld.observe``) is timed too.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from collections.abc import Callable, Sequence

import numpy as np


def _poses(n_others: int, frames: int, seed: int) -> np.ndarray:
    """``(frames, 1 + n_others, 3)`` world poses: the viewer drives an arc, the others keep
    (jittered) positions 0.5-2.5 m around it."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) * 0.05
    out = np.zeros((frames, 1 + n_others, 3))
    out[:, 0, 0] = 3.0 + 0.5 * t
    out[:, 0, 1] = -2.0 + 0.1 * t**2
    out[:, 0, 2] = 0.2 * t
    dist = np.linspace(0.6, 2.5, max(n_others, 1))[:n_others]
    bear = np.linspace(-math.pi, math.pi, n_others, endpoint=False) + 0.3
    for k in range(n_others):
        a = out[:, 0, 2] + bear[k] + 0.05 * rng.standard_normal(frames)
        d = dist[k] + 0.02 * rng.standard_normal(frames)
        out[:, k + 1, 0] = out[:, 0, 0] + d * np.cos(a)
        out[:, k + 1, 1] = out[:, 0, 1] + d * np.sin(a)
        out[:, k + 1, 2] = rng.uniform(-math.pi, math.pi) + 0.3 * t
    return out


def _time(fn: Callable[[np.ndarray], object], poses: np.ndarray, warmup: int = 10) -> np.ndarray:
    for i in range(min(warmup, len(poses))):
        fn(poses[i])
    ts = np.empty(len(poses))
    for i, p in enumerate(poses):
        t0 = time.perf_counter()
        fn(p)
        ts[i] = time.perf_counter() - t0
    return ts * 1e3


def main(argv: Sequence[str] | None = None) -> int:
    import cv2

    from omniform.perception.camera import CameraModel
    from omniform.world_sim.features import FeatureWorld
    from omniform.world_sim.render import Renderer
    from omniform.world_sim.texture import procedural_ground

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 768])
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 3, 6])
    ap.add_argument("--xi", type=float, default=1.0)
    ap.add_argument("--threads", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args(argv)

    default_threads = cv2.getNumThreads()
    print(
        f"# bench_render: python {platform.python_version()}, numpy {np.__version__}, "
        f"opencv {cv2.__version__}, {os.cpu_count()} cpus, xi={args.xi}, "
        f"{args.frames} frames per row in {args.rounds} interleaved rounds"
    )
    t0 = time.perf_counter()
    procedural_ground(1)
    t_texture = time.perf_counter() - t0
    samples: dict[tuple[int, int, int, bool], list[np.ndarray]] = {}
    build: dict[int, float] = {}
    per_round = max(args.frames // args.rounds, 1)
    for size in args.sizes:
        cam = CameraModel.for_image(args.xi, size, size, 0.5)
        t0 = time.perf_counter()
        r = Renderer(cam, 0.15, 0.3, seed=1)
        build[size] = time.perf_counter() - t0
        poses = {n: _poses(n, per_round * args.rounds, seed=n) for n in args.robots}
        for rnd in range(args.rounds):
            for th in args.threads:
                cv2.setNumThreads(th if th > 0 else default_threads)
                for n in args.robots:
                    for labels in (False, True):

                        def frame(p: np.ndarray, lb: bool = labels, rr: Renderer = r) -> object:
                            return rr.render(p, 0, labels=lb)

                        chunk = poses[n][rnd * per_round : (rnd + 1) * per_round]
                        samples.setdefault((th, size, n, labels), []).append(_time(frame, chunk))
    cv2.setNumThreads(default_threads)
    print("| cv2 threads | size | robots | labels | median ms | p90 ms |")
    print("|---|---|---|---|---|---|")
    medians: dict[tuple[int, int, int, bool], float] = {}
    for th in args.threads:
        n_th = th if th > 0 else default_threads
        for size in args.sizes:
            for n in args.robots:
                for labels in (False, True):
                    ms = np.concatenate(samples[(th, size, n, labels)])
                    med, p90 = float(np.median(ms)), float(np.percentile(ms, 90))
                    medians[(th, size, n, labels)] = med
                    print(
                        f"| {n_th} | {size} | {n} | {'on' if labels else 'off'} | "
                        f"{med:.2f} | {p90:.2f} |"
                    )
    print()
    print(f"procedural ground texture (2048x2048 + pyramid, once per process): {t_texture:.2f} s")
    print("| size | renderer construction (s) |")
    print("|---|---|")
    for size, sec in build.items():
        print(f"| {size} | {sec:.2f} |")
    if 0 in args.threads and 1 in args.threads:
        ratios = [
            medians[(1, s, n, lb)] / medians[(0, s, n, lb)]
            for s in args.sizes
            for n in args.robots
            for lb in (False, True)
        ]
        print()
        print(
            f"1-thread / default-thread median ratio: median {np.median(ratios):.2f} "
            f"(min {min(ratios):.2f}, max {max(ratios):.2f})"
        )
    print()
    print("| features: size | robots | median ms | p90 ms | points |")
    print("|---|---|---|---|---|")
    for size in (512,):
        cam = CameraModel.for_image(args.xi, size, size, 0.5)
        for n in args.robots:
            fw = FeatureWorld(cam, 0.15, 0.3, n + 1, seed=1)
            fposes = _poses(n, args.frames, seed=n)

            def observe(p: np.ndarray, w: FeatureWorld = fw) -> object:
                return w.observe(p, 0)

            ms = _time(observe, fposes)
            pts = len(fw.observe(fposes[0], 0))
            print(f"| {size} | {n} | {np.median(ms):.2f} | {np.percentile(ms, 90):.2f} | {pts} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
