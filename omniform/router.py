"""``omniform router``: a Zenoh router the other processes connect to as clients.

It opens one Zenoh session in router mode on the given endpoints (multicast scouting off), prints
``omniform router listening on <endpoints>`` to stdout once it is up, and runs until SIGINT or
SIGTERM (or ``--duration`` seconds), then closes the session and exits 0. An external ``zenohd``
with the same endpoints serves the same purpose.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

from omniform.bus import BusError, BusOptions, add_bus_arguments, make_config, options_from_args
from omniform.lifecycle import install_stop_handlers

__all__ = ["configure", "run", "run_cli"]

READY = "omniform router listening on"


def configure(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser, default_mode="router")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: run until SIGINT/SIGTERM)",
    )


def run(session: Any, opts: BusOptions, stop: threading.Event, duration: float | None) -> None:
    """Keep the router session up until ``stop`` is set or ``duration`` seconds have passed."""
    print(f"{READY} {', '.join(opts.listen)} (zid {session.zid()})", flush=True)
    deadline = None if duration is None else time.monotonic() + duration
    while not stop.is_set():
        if deadline is not None and time.monotonic() >= deadline:
            break
        stop.wait(0.2)


def run_cli(args: argparse.Namespace) -> int:
    try:
        opts = options_from_args(args)
    except BusError as exc:
        print(f"omniform router: {exc}", file=sys.stderr)
        return 2
    if opts.mode != "router":
        print("omniform router: --mode must be router", file=sys.stderr)
        return 2
    if not opts.listen and opts.config is None:
        print("omniform router: give --listen tcp/127.0.0.1:PORT (or --config)", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print("omniform router: --duration must be > 0", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    import zenoh

    try:
        session = zenoh.open(make_config(opts))
    except zenoh.ZError as exc:
        print(f"omniform router: cannot open the router session: {exc}", file=sys.stderr)
        return 1
    try:
        run(session, opts, stop, args.duration)
    finally:
        session.close()
    print("omniform router stopped", flush=True)
    return 0
