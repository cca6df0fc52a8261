"""Bus flags -> zenoh.Config, key space."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from omniform.bus import (
    BusError,
    BusOptions,
    Keys,
    add_bus_arguments,
    make_config,
    options_from_args,
)


def test_flags_to_config() -> None:
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    args = p.parse_args(["--connect", "tcp/127.0.0.1:7447", "--mode", "client"])
    opts = options_from_args(args)
    assert opts.connect == ("tcp/127.0.0.1:7447",) and opts.mode == "client"
    conf = make_config(opts)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "client"
    assert BusOptions(mode="client", connect=opts.connect).to_args() == [
        "--mode",
        "client",
        "--connect",
        "tcp/127.0.0.1:7447",
    ]


def test_config_file_then_flags(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    conf = make_config(BusOptions(mode="router", config=f))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


def test_bad_options(tmp_path: Path) -> None:
    with pytest.raises(BusError, match="mode"):
        BusOptions(mode="satellite")
    with pytest.raises(BusError, match="endpoint"):
        BusOptions(connect=("127.0.0.1:7447",))
    with pytest.raises(BusError, match="does not exist"):
        BusOptions(config=tmp_path / "none.json5")
    with pytest.raises(BusError):
        Keys("a/b")


def test_keys() -> None:
    k = Keys("w1")
    assert k.camera("f1") == "omniform/w1/robot/f1/camera"
    assert k.cmd_vel("f1") == "omniform/w1/robot/f1/cmd_vel"
    assert k.truth == "omniform/w1/sim/truth"
    assert Keys.robot_of(k.cmd_vel("f2")) == "f2"
    assert Keys.robot_of("omniform/w1/sim/clock") is None
