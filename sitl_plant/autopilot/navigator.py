"""Navigator helpers of the emulated autopilot: setpoint smoothing, geofence geometry and
mission-item targets. Pure functions on floats and tuples (3-vectors as ``Vec3`` tuples,
NED, m); :mod:`sitl_plant.autopilot.core` uses them.

Setpoint smoothing (:func:`traj_step`) stands in for PX4's jerk-limited trajectory generator
in the auto modes: the position setpoint moves towards the goal with its velocity limited
(horizontal / up / down separately, scaled along the direction of travel), its acceleration
limited (horizontal and vertical separately) and a braking profile ``v = √(2 a d)``, so the
vehicle stops at the goal without overshoot. The setpoint's velocity is the feedforward of
the position loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl_plant.autopilot.geo import MapProjection
from sitl_plant.autopilot.mission import (
    NAV_FENCE_CIRCLE_EXCLUSION,
    NAV_FENCE_CIRCLE_INCLUSION,
    NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
    NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    Mission,
    MissionItem,
)

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)
_TWO_PI = 2.0 * math.pi
_ARRIVE_DIST_M = 1e-3  # snap to the goal below this distance ...
_ARRIVE_SPEED_M_S = 0.02  # ... and this setpoint speed


def wrap_pi(a: float) -> float:
    """Angle wrapped to (−π, π]."""
    return math.pi - (math.pi - a) % _TWO_PI


def traj_step(pos: Vec3, vel: Vec3, goal: Vec3, v_xy: float, v_up: float, v_dn: float,
              a_xy: float, a_z: float, dt: float) -> tuple[Vec3, Vec3, bool]:
    """One step of the setpoint towards ``goal``: (new position, new velocity, arrived).

    Speed limits: horizontal ``v_xy``, climb ``v_up``, descent ``v_dn`` (m/s, > 0);
    acceleration limits ``a_xy``, ``a_z`` (m/s², > 0). The desired velocity points at the goal
    with the largest speed the limits allow and ``√(2 a d)`` for braking (``a`` the
    acceleration available along the direction); the velocity follows it within the
    acceleration limits (semi-implicit Euler). ``arrived`` once the setpoint sits on the goal.
    """
    dx, dy, dz = goal[0] - pos[0], goal[1] - pos[1], goal[2] - pos[2]
    vx, vy, vz = vel
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    if d < _ARRIVE_DIST_M and vx * vx + vy * vy + vz * vz < _ARRIVE_SPEED_M_S**2:
        return goal, ZERO3, True
    if d > 1e-9:
        ux, uy, uz = dx / d, dy / d, dz / d
        uh = math.sqrt(ux * ux + uy * uy)
        s = math.inf
        acc = math.inf
        if uh > 1e-9:
            s = v_xy / uh
            acc = a_xy / uh
        if abs(uz) > 1e-9:
            s = min(s, (v_dn if uz > 0.0 else v_up) / abs(uz))
            acc = min(acc, a_z / abs(uz))
        # Braking: the speed from which the available deceleration stops exactly at the goal,
        # never more than the distance covered in one step.
        s = min(s, math.sqrt(2.0 * acc * d), d / dt)
        wx, wy, wz = ux * s, uy * s, uz * s
    else:
        wx = wy = wz = 0.0
    ex, ey, ez = wx - vx, wy - vy, wz - vz
    lim = a_xy * dt
    eh2 = ex * ex + ey * ey
    if eh2 > lim * lim:
        k = lim / math.sqrt(eh2)
        ex, ey = ex * k, ey * k
    lz = a_z * dt
    ez = min(max(ez, -lz), lz)
    vx, vy, vz = vx + ex, vy + ey, vz + ez
    return (pos[0] + vx * dt, pos[1] + vy * dt, pos[2] + vz * dt), (vx, vy, vz), False


def stopping_point(pos: Vec3, vel: Vec3, a_xy: float, a_z: float) -> Vec3:
    """Where a setpoint at ``pos`` moving at ``vel`` comes to rest braking at ``a_xy``/``a_z``
    (the point Hold keeps when entered in motion)."""
    vx, vy, vz = vel
    vh = math.sqrt(vx * vx + vy * vy)
    k = vh / (2.0 * a_xy)
    return (pos[0] + vx * k, pos[1] + vy * k, pos[2] + vz * abs(vz) / (2.0 * a_z))


def yaw_step(yaw: float, target: float, rate_max_rad_s: float, dt: float) -> tuple[float, float]:
    """Heading setpoint turned towards ``target`` at most ``rate_max_rad_s``: (yaw, yaw rate)."""
    e = wrap_pi(target - yaw)
    lim = rate_max_rad_s * dt
    step = min(max(e, -lim), lim)
    return wrap_pi(yaw + step), step / dt


# ------------------------------------------------------------------------------------------
# Geofence
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FenceShape:
    """One geofence area in the local frame (north, east in m).

    ``vertices`` for a polygon (≥ 3, in order), ``center``/``radius_m`` for a circle;
    ``inclusion`` True = the vehicle must be inside (of at least one inclusion area),
    False = it must stay out.
    """

    inclusion: bool
    vertices: tuple[tuple[float, float], ...] = ()
    center: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 0.0

    def contains(self, north_m: float, east_m: float) -> bool:
        if self.vertices:
            return point_in_polygon(north_m, east_m, self.vertices)
        dn, de = north_m - self.center[0], east_m - self.center[1]
        return dn * dn + de * de <= self.radius_m * self.radius_m


def point_in_polygon(north_m: float, east_m: float,
                     vertices: tuple[tuple[float, float], ...]) -> bool:
    """Even-odd ray casting (a point on an edge may fall either way)."""
    inside = False
    n = len(vertices)
    j = n - 1
    for i in range(n):
        ni, ei = vertices[i]
        nj, ej = vertices[j]
        if (ei > east_m) != (ej > east_m):
            n_cross = ni + (east_m - ei) * (nj - ni) / (ej - ei)
            if north_m < n_cross:
                inside = not inside
        j = i
    return inside


def build_fence(fence: Mission, proj: MapProjection) -> tuple[FenceShape, ...]:
    """Areas of a geofence mission (mission_type 1) in the local frame of ``proj``.

    Polygon vertices follow each other (count in param1, checked by the mission service);
    circles take their radius from param1; return points are ignored.
    """
    shapes: list[FenceShape] = []
    items = fence.items
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in (NAV_FENCE_POLYGON_VERTEX_INCLUSION, NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            n = int(it.param1)
            verts = tuple(proj.project(v.lat_deg, v.lon_deg) for v in items[i:i + n])
            shapes.append(FenceShape(it.command == NAV_FENCE_POLYGON_VERTEX_INCLUSION, verts))
            i += max(n, 1)
            continue
        if it.command in (NAV_FENCE_CIRCLE_INCLUSION, NAV_FENCE_CIRCLE_EXCLUSION):
            shapes.append(FenceShape(it.command == NAV_FENCE_CIRCLE_INCLUSION,
                                     center=proj.project(it.lat_deg, it.lon_deg),
                                     radius_m=float(it.param1)))
        i += 1
    return tuple(shapes)


def fence_violation(shapes: tuple[FenceShape, ...], pos: Vec3, home: Vec3, max_hor_m: float,
                    max_ver_m: float) -> str | None:
    """Why ``pos`` (NED) breaks the fence, or None. ``max_hor_m``: horizontal distance from
    ``home``; ``max_ver_m``: height above home (0 = off). Areas: inside at least one inclusion
    area (if there is any) and outside every exclusion area (PX4's rule)."""
    n, e = pos[0], pos[1]
    if max_hor_m > 0.0:
        dh = math.hypot(n - home[0], e - home[1])
        if dh > max_hor_m:
            return f"horizontal distance {dh:.1f} m > GF_MAX_HOR_DIST {max_hor_m:g} m"
    if max_ver_m > 0.0:
        h = home[2] - pos[2]
        if h > max_ver_m:
            return f"height {h:.1f} m > GF_MAX_VER_DIST {max_ver_m:g} m"
    if shapes:
        has_incl = False
        in_incl = False
        for s in shapes:
            if s.inclusion:
                has_incl = True
                in_incl = in_incl or s.contains(n, e)
            elif s.contains(n, e):
                return "inside an exclusion area"
        if has_incl and not in_incl:
            return "outside the inclusion area"
    return None


# ------------------------------------------------------------------------------------------
# Mission items
# ------------------------------------------------------------------------------------------


def item_position(item: MissionItem, proj: MapProjection, home_alt_amsl_m: float,
                  current: Vec3) -> Vec3:
    """NED target of a positional mission item about ``proj``'s reference.

    Altitude: frames 3/6 above home (``home_alt_amsl_m``), 0/5 AMSL; a NaN altitude keeps the
    current one. Latitude = longitude = 0 keeps the current horizontal position (PX4's
    convention for land/take-off/loiter items sent without a position).
    """
    if item.x == 0 and item.y == 0:
        n, e = current[0], current[1]
    else:
        n, e = proj.project(item.lat_deg, item.lon_deg)
    z = item.z
    if z != z:
        d = current[2]
    else:
        alt = home_alt_amsl_m + z if item.alt_is_relative else z
        d = proj.ref.alt_amsl_m - alt
    return n, e, d
