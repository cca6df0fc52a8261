"""Controller parameters and the command type shared by every control law.

* :class:`ControllerGains`: gains, the desired image position ``(r_d, alpha_d)`` and the safe
  annulus ``r_min <= r <= r_max`` (collision avoidance).
* :class:`PlantModel`: what the law must know about the follower and its camera: the mirror
  parameter ``xi``, the camera-frame height ``depth_z < 0`` of the leader's reference point (the
  plane on which lambda of (8) is evaluated) and the robot's speed limits.
* :class:`Command`: the limited ``(v, omega)`` a law returns, with whether (and why) it had to
  saturate or fall back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "ANGLE_FEEDBACK",
    "Command",
    "ControllerError",
    "ControllerGains",
    "PlantModel",
]

ANGLE_FEEDBACK = ("wrapped", "sin")


class ControllerError(ValueError):
    """Invalid controller parameters or a malformed input (wrong shape, bad ``dt``)."""


@dataclass(frozen=True)
class Command:
    """A follower command ``(v, omega)`` that is always finite and within the robot's limits.

    Attributes:
        v: forward speed (m/s).
        omega: turn rate (rad/s).
        saturated: the law's exact value could not be applied (a limit, a singular
            configuration, an input outside the safe annulus, or an invalid input).
        reason: empty when not saturated, otherwise a short comma-separated explanation.
    """

    v: float
    omega: float
    saturated: bool = False
    reason: str = ""

    @classmethod
    def stop(cls, reason: str) -> Command:
        """The zero command, flagged with ``reason`` (used for invalid inputs)."""
        return cls(0.0, 0.0, True, reason)


def _positive(name: str, val: float) -> None:
    if not (math.isfinite(val) and val > 0.0):
        raise ControllerError(f"{name}={val!r} must be finite and > 0")


@dataclass(frozen=True)
class ControllerGains:
    """Gains and set-points of the visual-servoing laws (9) and (11).

    Attributes:
        k1: gain on ``e_r = r - r_d`` (law (11)) or on ``x - x_d`` (law (9)), > 0.
        k2: gain on ``e_alpha = alpha - alpha_d`` (law (11)) or on ``y - y_d`` (law (9)), > 0.
        ki: integral gain on ``e_r`` (0 = none; law (11) only).
        r_d: desired calibrated radius of the leader's image, ``r_min < r_d < r_max``.
        alpha_d: desired bearing (rad).
        angle_feedback: ``"wrapped"`` (``k2 wrap(e_alpha)``, Remark 3.1) or ``"sin"``
            (``k2 sin(e_alpha)``, smooth with a spurious critical point at ``e_alpha = pi``).
        r_min, r_max: the safe annulus in the image; a *smaller* r means a *closer* leader.
        avoidance: shape the radial feedback with the navigation function of
            :mod:`omniform.control.navigation` (collision avoidance); ``False`` gives the plain
            linear feedback ``k1 e_r`` of (11).
        integral_limit: anti-windup bound on the integral state ``|I| <= integral_limit``
            (calibrated units times seconds).
        radial_cap: bound on the radial drive ``|k1 d(eta^2/2)/dr|`` of the navigation function
            (it grows without bound at the annulus boundary; the cap keeps the command
            continuous in alpha there).
    """

    k1: float = 2.5
    k2: float = 1.76
    ki: float = 0.0
    r_d: float = 1.0 / math.sqrt(2.0)
    alpha_d: float = 0.0
    angle_feedback: str = "wrapped"
    r_min: float = 0.45
    r_max: float = 0.9
    avoidance: bool = True
    integral_limit: float = 0.5
    radial_cap: float = 10.0

    def __post_init__(self) -> None:
        _positive("k1", self.k1)
        _positive("k2", self.k2)
        if not (math.isfinite(self.ki) and self.ki >= 0.0):
            raise ControllerError(f"ki={self.ki!r} must be finite and >= 0")
        if not math.isfinite(self.alpha_d):
            raise ControllerError(f"alpha_d={self.alpha_d!r} must be finite")
        if self.angle_feedback not in ANGLE_FEEDBACK:
            raise ControllerError(
                f"angle_feedback={self.angle_feedback!r} must be one of {ANGLE_FEEDBACK}"
            )
        for name in ("r_min", "r_max", "r_d"):
            _positive(name, getattr(self, name))
        if not self.r_min < self.r_d < self.r_max:
            raise ControllerError(
                f"need r_min < r_d < r_max, got {self.r_min!r}, {self.r_d!r}, {self.r_max!r}"
            )
        _positive("integral_limit", self.integral_limit)
        _positive("radial_cap", self.radial_cap)

    @property
    def xy_d(self) -> tuple[float, float]:
        """The desired calibrated leader position ``(r_d cos alpha_d, r_d sin alpha_d)``."""
        return (self.r_d * math.cos(self.alpha_d), self.r_d * math.sin(self.alpha_d))


@dataclass(frozen=True)
class PlantModel:
    """The follower as the laws see it.

    Attributes:
        xi: mirror parameter in [0, 1].
        depth_z: camera-frame Z (< 0) of the plane of the leader's reference point
            (``-WorldSpec.reference_depth``).
        v_max, omega_max: limits of ``|v|`` (m/s) and ``|omega|`` (rad/s), > 0.
    """

    xi: float = 1.0
    depth_z: float = -0.35
    v_max: float = 1.5
    omega_max: float = 3.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.xi) and 0.0 <= self.xi <= 1.0):
            raise ControllerError(f"xi={self.xi!r} must be in [0, 1]")
        if not (math.isfinite(self.depth_z) and self.depth_z < 0.0):
            raise ControllerError(f"depth_z={self.depth_z!r} must be finite and < 0")
        _positive("v_max", self.v_max)
        _positive("omega_max", self.omega_max)

    @property
    def horizon(self) -> float:
        """Calibrated radius of the horizon ``1/xi`` (``inf`` for ``xi = 0``)."""
        return math.inf if self.xi == 0.0 else 1.0 / self.xi
