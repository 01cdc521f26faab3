"""Reference trajectories: analytic, at least twice differentiable (paper Assumption 1)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from companion.params import ConfigError
from companion.types import TrajectoryPoint, build_trajectory_point


class Trajectory(Protocol):
    def sample(self, t_s: float) -> TrajectoryPoint: ...


@dataclass(frozen=True, slots=True)
class Helix:
    """The paper's §3 cleaning path, in NED with the third component read as altitude:

    ``p_d(t) = origin + [a_x cos(w t), a_y sin(w t), −c t]`` (paper: a_x = 2, a_y = 1,
    w = π/2, c = 0.5 m/s), ψ_d = ``yaw_rad``. Derivatives are analytic up to jerk.
    """

    origin_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    amp_x_m: float = 2.0
    amp_y_m: float = 1.0
    omega_rad_s: float = math.pi / 2.0
    climb_m_s: float = 0.5
    yaw_rad: float = 0.0

    def sample(self, t_s: float) -> TrajectoryPoint:
        w = self.omega_rad_s
        c, s = math.cos(w * t_s), math.sin(w * t_s)
        ax, ay = self.amp_x_m, self.amp_y_m
        o = self.origin_ned_m
        return build_trajectory_point(  # (pos, vel, acc, jerk, yaw, yaw rate 0, yaw acc 0)
            np.array([o[0] + ax * c, o[1] + ay * s, o[2] - self.climb_m_s * t_s]),
            np.array([-ax * w * s, ay * w * c, -self.climb_m_s]),
            np.array([-ax * w * w * c, -ay * w * w * s, 0.0]),
            np.array([ax * w**3 * s, -ay * w**3 * c, 0.0]),
            self.yaw_rad, 0.0, 0.0,
        )


@dataclass(frozen=True, slots=True)
class Hover:
    """Hold one position and yaw."""

    pos_ned_m: tuple[float, float, float] = (0.0, 0.0, -5.0)
    yaw_rad: float = 0.0

    def sample(self, t_s: float) -> TrajectoryPoint:
        z = np.zeros(3)
        return TrajectoryPoint(np.array(self.pos_ned_m, dtype=float), z, z.copy(), z.copy(),
                               self.yaw_rad)


@dataclass(frozen=True, slots=True)
class Line:
    """Constant-velocity line pass (e.g. a cleaning pass along an insulator string), smooth
    start: velocity ramps up with a quintic over ``ramp_s`` (C² at both ends)."""

    start_ned_m: tuple[float, float, float] = (0.0, 0.0, -5.0)
    vel_ned_m_s: tuple[float, float, float] = (0.5, 0.0, 0.0)
    ramp_s: float = 2.0
    yaw_rad: float = 0.0

    def sample(self, t_s: float) -> TrajectoryPoint:
        v = np.array(self.vel_ned_m_s, dtype=float)
        p0 = np.array(self.start_ned_m, dtype=float)
        T = self.ramp_s
        if t_s <= 0.0:
            z = np.zeros(3)
            return TrajectoryPoint(p0, z, z.copy(), z.copy(), self.yaw_rad)
        if t_s < T:
            x = t_s / T
            # speed profile s(x) = 10x³ − 15x⁴ + 6x⁵ (0→1, zero slope and curvature at ends)
            sv = 10 * x**3 - 15 * x**4 + 6 * x**5
            dsv = (30 * x**2 - 60 * x**3 + 30 * x**4) / T
            ddsv = (60 * x - 180 * x**2 + 120 * x**3) / T**2
            # position = ∫ v s = v T (2.5x⁴ − 3x⁵ + x⁶)
            pos = p0 + v * T * (2.5 * x**4 - 3 * x**5 + x**6)
            return TrajectoryPoint(pos, v * sv, v * dsv, v * ddsv, self.yaw_rad)
        pos = p0 + v * (T * 0.5 + (t_s - T))
        z = np.zeros(3)
        return TrajectoryPoint(pos, v.copy(), z, z.copy(), self.yaw_rad)


TRAJECTORY_TYPES: dict[str, type] = {"helix": Helix, "hover": Hover, "line": Line}


def trajectory_from_table(t: Mapping[str, Any], source: str) -> Trajectory:
    """A trajectory from a TOML ``[trajectory]`` table (``type`` = helix | hover | line, the
    other keys the dataclass's fields; vectors as 3 numbers). Raises ConfigError naming
    ``source``, the field and what is allowed."""
    kind = t.get("type", "helix")
    if kind not in TRAJECTORY_TYPES:
        raise ConfigError(f"{source}: [trajectory].type = {kind!r}: must be one of "
                          f"{sorted(TRAJECTORY_TYPES)}")
    cls = TRAJECTORY_TYPES[kind]
    kwargs: dict[str, Any] = {}
    names = set(cls.__dataclass_fields__)
    for k, v in t.items():
        if k == "type":
            continue
        if k not in names:
            raise ConfigError(f"{source}: [trajectory].{k}: unknown for type {kind!r}; "
                              f"allowed: {', '.join(sorted(names))}")
        if isinstance(v, list):
            if len(v) != 3 or not all(isinstance(x, int | float) and not isinstance(x, bool)
                                      and math.isfinite(x) for x in v):
                raise ConfigError(f"{source}: [trajectory].{k}: expected 3 finite numbers")
            kwargs[k] = tuple(float(x) for x in v)
        elif isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
            kwargs[k] = float(v)
        else:
            raise ConfigError(f"{source}: [trajectory].{k}: expected a number, got {v!r}")
    if kind == "line" and kwargs.get("ramp_s", 2.0) <= 0:
        raise ConfigError(f"{source}: [trajectory].ramp_s: must be > 0")
    return cls(**kwargs)
