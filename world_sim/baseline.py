"""The perfect-perception closed loop (the baseline): ``omniform baseline SCENARIO --out DIR``.

One process, no images, no network. Every tick ``k`` (sim time ``t = k dt``):

1. the world (:class:`omniform.world_sim.world.World`) checks contacts at the poses ``P_k``
   (collisions and arena exits halt the robots involved);
2. the robots are visited in follow order (leaders first): a leader takes its scheduled
   ``(v, omega)``; a follower gets the **exact** calibrated image position of its leader's
   reference point (the centre of its body, ``reference_depth`` below the follower's camera,
   projected with (2)) and the **exact** feed-forward ``d_lf = G(x, y) (F_lf, omega_l)`` of (8),
   with ``F_lf`` of (7) from the true poses and the leader's command *as applied* over this tick
   (its limits and halting included), and its controller (:func:`omniform.control.make_controller`)
   gives a command;
3. the world applies the limits (:func:`omniform.robots.unicycle.apply_limits`) and integrates
   every robot with the exact arc (:func:`omniform.robots.unicycle.step`);
4. the trajectory file gets one row per robot (poses ``P_k`` and the commands applied over
   ``[t_k, t_k + dt)``); after the last step the final poses are written with zero commands.

Then ``metrics.json`` (:mod:`omniform.deploy.metrics`) and the PNG plots
(:mod:`omniform.deploy.plots`) are computed from the trajectory file and the scenario only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from omniform.deploy.scenario import Scenario, ScenarioError, load_scenario
from omniform.robots import unicycle

__all__ = [
    "BaselineResult",
    "configure",
    "follow_order",
    "leader_observation",
    "run_baseline",
    "run_cli",
]


@dataclass
class BaselineResult:
    """What a baseline run produced.

    Attributes:
        trajectory: path of the trajectory CSV.
        ticks: number of integration steps.
        wall_s: wall time of the simulation loop (s).
        saturated: per follower, the fraction of ticks whose command saturated.
        reasons: per follower, how often each saturation reason occurred.
    """

    trajectory: Path
    ticks: int
    wall_s: float
    saturated: dict[str, float] = field(default_factory=dict)
    reasons: dict[str, dict[str, int]] = field(default_factory=dict)


def follow_order(sc: Scenario) -> list[int]:
    """Robot indices ordered so that every follower comes after the robot it follows."""
    by_name = {r.name: i for i, r in enumerate(sc.robots)}

    def depth(i: int) -> int:
        n = 0
        r = sc.robots[i]
        while r.role == "follower" and r.follows is not None:
            r = sc.robots[by_name[r.follows]]
            n += 1
        return n

    return sorted(range(len(sc.robots)), key=lambda i: (depth(i), i))


def leader_observation(
    leader: np.ndarray,
    follower: np.ndarray,
    u_leader: np.ndarray,
    xi: float,
    reference_depth: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The exact calibrated image position ``(2,)`` of the leader's reference point in the
    follower's camera and the exact Cartesian feed-forward ``d_lf`` ``(2,)`` for the leader's
    applied command ``u_leader = (v_l, omega_l)``."""
    from omniform.perception.camera import feedforward_matrix, project

    rel = unicycle.relative_pose(leader, follower)
    q = np.array([rel[0], rel[1], -reference_depth])
    xy, _ = project(q, xi)
    v_l, w_l = float(u_leader[0]), float(u_leader[1])
    F = unicycle.leader_feedforward(leader, follower, v_l, w_l)
    G = feedforward_matrix(xy, xi, -reference_depth)
    d = G @ np.array([F[0], F[1], w_l])
    return np.asarray(xy, dtype=np.float64), np.asarray(d, dtype=np.float64)


def run_baseline(
    sc: Scenario, out_dir: Path, duration: float | None = None, fsync: bool = False
) -> BaselineResult:
    """Run the perfect-perception closed loop of ``sc``; write ``out_dir/trajectory.csv``.

    ``duration`` overrides the scenario's (s). The writer flushes every tick; ``fsync`` also
    syncs it to disk each tick (the world process does; a single-process run need not).
    """
    from omniform.control import make_controller
    from omniform.world_sim.trajectory import TrajectoryRow, TrajectoryWriter
    from omniform.world_sim.world import World

    world = World(sc)
    spec = sc.world
    dt = spec.dt
    steps = spec.steps if duration is None else int(round(duration / dt))
    order = follow_order(sc)
    index = {r.name: i for i, r in enumerate(sc.robots)}
    controllers = {
        i: make_controller(r, spec) for i, r in enumerate(sc.robots) if r.role == "follower"
    }
    n_sat = {sc.robots[i].name: 0 for i in controllers}
    reasons: dict[str, dict[str, int]] = {sc.robots[i].name: {} for i in controllers}
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "trajectory.csv"
    t0 = time.perf_counter()
    with TrajectoryWriter(path, fsync=fsync) as writer:
        for k in range(steps + 1):
            t = k * dt
            world.contacts()
            if k == steps:  # the final pose, no command
                applied = np.zeros((world.n, 2))
            else:
                requested: dict[str, tuple[float, float]] = {}
                predicted = np.zeros((world.n, 2))
                for i in order:
                    robot = sc.robots[i]
                    if robot.role == "leader":
                        cmd = robot.command_at(t)
                    else:
                        j = index[str(robot.follows)]
                        xy, d = leader_observation(
                            world.poses[j],
                            world.poses[i],
                            predicted[j],
                            spec.xi,
                            spec.reference_depth,
                        )
                        c = controllers[i].command(xy, d, dt)
                        cmd = (c.v, c.omega)
                        if c.saturated:
                            n_sat[robot.name] += 1
                            for why in c.reason.split(", "):
                                reasons[robot.name][why] = reasons[robot.name].get(why, 0) + 1
                    requested[robot.name] = cmd
                    if not world.halted[i]:
                        predicted[i], _ = unicycle.apply_limits(
                            cmd, world.params[i], world.applied[i], dt
                        )
                applied, _ = world.apply(requested)
            writer.write_tick(
                k,
                t,
                [
                    TrajectoryRow.from_arrays(
                        name, world.poses[i], applied[i], "halted" if world.halted[i] else "ok"
                    )
                    for i, name in enumerate(world.names)
                ],
            )
            if k < steps:
                world.advance(applied)
    wall = time.perf_counter() - t0
    return BaselineResult(
        trajectory=path,
        ticks=steps,
        wall_s=wall,
        saturated={n: c / max(1, steps) for n, c in n_sat.items()},
        reasons=reasons,
    )


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="a shipped scenario name (e.g. paper-line) or a file")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--duration", type=float, default=None, help="override the duration (s)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def _num(v: float | None, scale: float = 1.0, nd: int = 2) -> str:
    return "-" if v is None else f"{v * scale:.{nd}f}"


def _summary(sc: Scenario, res: BaselineResult, metrics: dict[str, Any]) -> str:
    lines = [
        f"baseline {sc.world.name}: {res.ticks} ticks of {sc.world.dt:g} s in {res.wall_s:.2f} s "
        f"wall -> {res.trajectory}"
    ]
    ttf = metrics.get("time_to_formation")
    lines.append(
        "time to formation: "
        + (f"{ttf:.2f} s" if ttf is not None else "never")
        + f"; min separation {metrics['min_separation']:.3f} m "
        f"(robot diameter {metrics['robot_diameter']:.2f} m); "
        f"collisions {metrics['collisions']}"
    )
    for name, f in metrics["followers"].items():
        t = f["time_to_formation"]
        lines.append(
            f"{name} (follows {f['leader']}): formation at "
            + (f"{t:.2f} s" if t is not None else "never")
            + f", saturated {100.0 * res.saturated.get(name, 0.0):.1f}% of ticks"
        )
        for ph in f["phases"]:
            lines.append(
                f"    {ph['t_start']:5.1f}-{ph['t_end']:5.1f} s (omega_l {ph['omega']:g}): "
                f"bearing err mean/max {_num(ph['bearing_error_mean_deg'])}/"
                f"{_num(ph['bearing_error_max_deg'])} deg, distance err mean/max "
                f"{_num(ph['distance_error_mean'], 100)}/{_num(ph['distance_error_max'], 100)} %, "
                f"in formation {_num(ph['in_formation_fraction'], 100, 0)}%, settled after "
                f"{_num(ph['settle_time'])} s"
            )
    return "\n".join(lines)


def run_cli(args: argparse.Namespace) -> int:
    from omniform.deploy.metrics import compute_metrics

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.duration is not None and not (0.0 < args.duration <= 1e6):
        print(f"error: --duration {args.duration} must be in (0, 1e6]", file=sys.stderr)
        return 2
    out: Path = args.out
    res = run_baseline(sc, out, duration=args.duration)
    from omniform.world_sim.trajectory import read_trajectory

    traj = read_trajectory(res.trajectory)
    metrics = compute_metrics(traj, sc)
    metrics["baseline"] = {
        "wall_s": res.wall_s,
        "ticks": res.ticks,
        "saturated_fraction": res.saturated,
        "saturation_reasons": res.reasons,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    if not args.no_plots:
        from omniform.deploy.plots import write_plots

        written = write_plots(traj, sc, out)
        metrics_paths = ", ".join(str(p) for p in written)
        print(f"plots: {metrics_paths}")
    print(_summary(sc, res, metrics))
    return 0
