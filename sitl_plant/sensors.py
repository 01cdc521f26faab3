"""What the simulated autopilot reports: attitude, local position and IMU, with noise and delay.

Three sensors, each on its own sample grid ``t_k = k / rate_hz``:

============  =========  ==================================================  ============
sensor        rate       measurement = truth + white noise (σ) + bias (σ_b)   latency
============  =========  ==================================================  ============
ATTITUDE      250 Hz     euler: σ 0.002 rad roll/pitch, 0.005 rad yaw,        0.004 s
                         σ_b 0.001 rad; body rates: σ 0.005, σ_b 0.001 rad/s
LOCAL_POS     25 Hz      pos: σ 0.01 m horizontal, 0.02 m vertical, σ_b 0;    0.020 s
(RTK-class)   (10–50)    vel: σ 0.02 m/s, σ_b 0
IMU           250 Hz     accel (specific force, FRD): σ 0.05, σ_b 0.02 m/s²;   0.002 s
                         gyro: σ 0.003, σ_b 0.0005 rad/s
============  =========  ==================================================  ============

Noise is Gaussian, independent per sample and axis; each bias is a constant drawn once per
suite (Gaussian, σ_b per axis) and exposed read-only for consistency tests. ATTITUDE's rate
bias is independent of the IMU gyro bias (an autopilot reports its own bias-corrected rates).
``SensorConfig.noise_scale`` multiplies every σ and σ_b; 0 gives the ideal sensors, which
return the truth exactly (``SensorConfig.ideal()``). Roll and yaw are wrapped to (−π, π].

:class:`SensorSuite` is the one object in the plant with mutable state (its random streams
and its queue of delayed samples). :meth:`SensorSuite.poll` is called at every physics step
with the current truth; a sample due at ``t_k`` is taken at the first poll with
``t_s ≥ t_k`` (using that poll's truth, so the physics step should divide the sensor
periods, as 1 kHz does; the grids start at the first grid point at or after the first poll,
which may be negative during a pre-roll) and released at the first poll with
``t_s ≥ t_k + latency_s``; its ``time_s`` is ``t_k``, not the release time. Grid points are
recognised within 1e-9 s. Determinism: for a seed, the j-th sample of each sensor always gets
the same noise, whatever the physics step, because every sensor draws from its own stream
(children of ``SeedSequence(seed)``: 0 biases, 1 attitude, 2 position, 3 IMU).
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.geometry import quat_to_euler_floats
from companion.params import ConfigError, ParamGroup, param
from companion.types import (
    Measurement,
    build_attitude_sample,
    build_imu_sample,
    build_position_sample,
)
from sitl_plant.physics import PlantOutput, RigidBodyState

_TIME_EPS_S = 1e-9
_BLOCK = 2048  # noise rows drawn at a time (per sensor)
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class AttitudeSensorConfig(ParamGroup):
    """ATTITUDE: Euler angles from the true quaternion, and body rates."""

    rate_hz: float = param("SENS_ATT_RATE", 250.0, 1.0, 1000.0, "Hz", "sample rate")
    euler_noise_rp_rad: float = param("SENS_ATT_N_RP", 0.002, 0.0, 0.5, "rad",
                                      "roll/pitch white-noise σ")
    euler_noise_yaw_rad: float = param("SENS_ATT_N_Y", 0.005, 0.0, 0.5, "rad",
                                       "yaw white-noise σ")
    euler_bias_rad: float = param("SENS_ATT_B_EUL", 0.001, 0.0, 0.5, "rad",
                                  "σ of the constant Euler bias, per axis")
    rate_noise_rad_s: float = param("SENS_ATT_N_W", 0.005, 0.0, 1.0, "rad/s",
                                    "body-rate white-noise σ")
    rate_bias_rad_s: float = param("SENS_ATT_B_W", 0.001, 0.0, 1.0, "rad/s",
                                   "σ of the constant body-rate bias, per axis")
    latency_s: float = param("SENS_ATT_LAT", 0.004, 0.0, 0.5, "s", "report delay")


@dataclass(frozen=True)
class PositionSensorConfig(ParamGroup):
    """LOCAL_POSITION_NED from an RTK-class GNSS/fusion: position and velocity in NED."""

    rate_hz: float = param("SENS_POS_RATE", 25.0, 10.0, 50.0, "Hz", "sample rate")
    pos_noise_h_m: float = param("SENS_POS_N_H", 0.01, 0.0, 10.0, "m",
                                 "north/east white-noise σ")
    pos_noise_v_m: float = param("SENS_POS_N_V", 0.02, 0.0, 10.0, "m", "down white-noise σ")
    vel_noise_m_s: float = param("SENS_VEL_N", 0.02, 0.0, 10.0, "m/s", "velocity noise σ")
    pos_bias_h_m: float = param("SENS_POS_B_H", 0.0, 0.0, 10.0, "m",
                                "σ of the constant north/east position bias")
    pos_bias_v_m: float = param("SENS_POS_B_V", 0.0, 0.0, 10.0, "m",
                                "σ of the constant down position bias")
    vel_bias_m_s: float = param("SENS_VEL_B", 0.0, 0.0, 10.0, "m/s",
                                "σ of the constant velocity bias, per axis")
    latency_s: float = param("SENS_POS_LAT", 0.02, 0.0, 0.5, "s", "report delay")


@dataclass(frozen=True)
class ImuSensorConfig(ParamGroup):
    """HIGHRES_IMU: accelerometer (specific force) and gyro in FRD."""

    rate_hz: float = param("SENS_IMU_RATE", 250.0, 1.0, 2000.0, "Hz", "sample rate")
    accel_noise_m_s2: float = param("SENS_ACC_N", 0.05, 0.0, 10.0, "m/s^2",
                                    "accelerometer white-noise σ")
    accel_bias_m_s2: float = param("SENS_ACC_B", 0.02, 0.0, 10.0, "m/s^2",
                                   "σ of the constant accelerometer bias, per axis")
    gyro_noise_rad_s: float = param("SENS_GYR_N", 0.003, 0.0, 1.0, "rad/s",
                                    "gyro white-noise σ")
    gyro_bias_rad_s: float = param("SENS_GYR_B", 0.0005, 0.0, 1.0, "rad/s",
                                   "σ of the constant gyro bias, per axis")
    latency_s: float = param("SENS_IMU_LAT", 0.002, 0.0, 0.5, "s", "report delay")


NOISE_SCALE_MAX = 100.0


@dataclass(frozen=True)
class SensorConfig:
    """The three sensors; ``noise_scale`` (0–100) multiplies every noise and bias σ."""

    attitude: AttitudeSensorConfig = field(default_factory=AttitudeSensorConfig)
    position: PositionSensorConfig = field(default_factory=PositionSensorConfig)
    imu: ImuSensorConfig = field(default_factory=ImuSensorConfig)
    noise_scale: float = 1.0

    def __post_init__(self) -> None:
        s = self.noise_scale
        if isinstance(s, bool) or not isinstance(s, int | float) or not (
                0.0 <= s <= NOISE_SCALE_MAX):
            raise ConfigError(f"SensorConfig.noise_scale = {s!r}: must be in "
                              f"[0, {NOISE_SCALE_MAX:g}]")

    @classmethod
    def ideal(cls) -> SensorConfig:
        """Default rates and latencies, no noise and no bias: the truth, delayed."""
        return cls(noise_scale=0.0)


_SECTIONS: dict[str, type[ParamGroup]] = {
    "attitude": AttitudeSensorConfig,
    "position": PositionSensorConfig,
    "imu": ImuSensorConfig,
}


def sensor_config_from_dict(d: Mapping[str, Any], source: str) -> SensorConfig:
    """Build from a ``[sensors]`` table: sub-tables ``attitude``, ``position``, ``imu`` (keys
    are the field names of the matching config class) and ``noise_scale``; all optional.
    Unknown keys and out-of-range values raise ConfigError naming ``source`` and the field."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"{source}: [sensors] must be a table, got {d!r}")
    allowed = (*_SECTIONS, "noise_scale")
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise ConfigError(f"{source}: [sensors] unknown key(s) {', '.join(unknown)}; "
                          f"allowed: {', '.join(allowed)}")
    kwargs: dict[str, Any] = {}
    for name, cls in _SECTIONS.items():
        if name in d:
            sub = d[name]
            if not isinstance(sub, Mapping):
                raise ConfigError(f"{source}: [sensors.{name}] must be a table, got {sub!r}")
            kwargs[name] = cls.from_mapping(sub, f"{source} [sensors.{name}]")
    if "noise_scale" in d:
        s = d["noise_scale"]
        if isinstance(s, bool) or not isinstance(s, int | float) or not (
                0.0 <= s <= NOISE_SCALE_MAX):
            raise ConfigError(f"{source} [sensors].noise_scale = {s!r}: must be in "
                              f"[0, {NOISE_SCALE_MAX:g}]")
        kwargs["noise_scale"] = float(s)
    return SensorConfig(**kwargs)


class _Stream:
    """Per-sensor white noise (6 columns, scaled by σ, bias added), drawn in blocks."""

    __slots__ = ("_rng", "_sigma", "_offset", "_block", "_row")

    def __init__(self, seed: np.random.SeedSequence, sigma: np.ndarray, offset: np.ndarray):
        self._rng = np.random.default_rng(seed)
        self._sigma = sigma
        self._offset = offset
        self._block = np.empty((0, 6))
        self._row = 0

    def next(self) -> np.ndarray:
        """(6,) σ·n + bias for the next sample; a view into the current block."""
        if self._row >= self._block.shape[0]:
            self._block = self._rng.standard_normal((_BLOCK, 6)) * self._sigma + self._offset
            self._row = 0
        r = self._block[self._row]
        self._row += 1
        return r


def _ro(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a.flags.writeable = False
    return a


def _wrap(x: float) -> float:
    # Only touch out-of-range values so the ideal sensor returns the truth bit for bit.
    if x > math.pi:
        return x - _TWO_PI
    if x <= -math.pi:
        return x + _TWO_PI
    return x


class SensorSuite:
    """The autopilot's sensors: see the module docstring for models, timing and determinism.

    Mutable (random streams and the delay queue): one suite per simulated run.
    """

    def __init__(self, config: SensorConfig | None = None, *,
                 seed: int | np.random.SeedSequence) -> None:
        cfg = config if config is not None else SensorConfig()
        self.config = cfg
        k = cfg.noise_scale
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        s_bias, s_att, s_pos, s_imu = ss.spawn(4)
        a, p, m = cfg.attitude, cfg.position, cfg.imu
        # Always draw all 18 bias values in a fixed order, so one σ does not shift the others.
        unit = np.random.default_rng(s_bias).standard_normal(18)
        bias_sigma = k * np.array(
            [a.euler_bias_rad] * 3 + [a.rate_bias_rad_s] * 3
            + [p.pos_bias_h_m] * 2 + [p.pos_bias_v_m] + [p.vel_bias_m_s] * 3
            + [m.accel_bias_m_s2] * 3 + [m.gyro_bias_rad_s] * 3)
        bias = unit * bias_sigma
        self._bias = bias
        self._att = _Stream(s_att, k * np.array([a.euler_noise_rp_rad] * 2
                                                + [a.euler_noise_yaw_rad]
                                                + [a.rate_noise_rad_s] * 3), bias[0:6])
        self._pos = _Stream(s_pos, k * np.array([p.pos_noise_h_m] * 2 + [p.pos_noise_v_m]
                                                + [p.vel_noise_m_s] * 3), bias[6:12])
        self._imu = _Stream(s_imu, k * np.array([m.accel_noise_m_s2] * 3
                                                + [m.gyro_noise_rad_s] * 3), bias[12:18])
        self._rates = (m.rate_hz, a.rate_hz, p.rate_hz)  # taking order at equal times
        self._latency = (m.latency_s, a.latency_s, p.latency_s)
        self._k = [0, 0, 0]
        self._next_sample = [0.0, 0.0, 0.0]
        self._queue: list[tuple[float, int, Measurement]] = []
        self._seq = 0
        self._started = False
        self._next_event = -math.inf

    # ---- truth the estimator tests need -------------------------------------------------
    @property
    def attitude_euler_bias_rad(self) -> np.ndarray:
        """(3,) constant roll/pitch/yaw bias of ATTITUDE (rad), read-only."""
        return _ro(self._bias[0:3])

    @property
    def attitude_rate_bias_rad_s(self) -> np.ndarray:
        """(3,) constant body-rate bias of ATTITUDE (rad/s), read-only."""
        return _ro(self._bias[3:6])

    @property
    def position_bias_ned_m(self) -> np.ndarray:
        """(3,) constant position bias of LOCAL_POSITION_NED (m), read-only."""
        return _ro(self._bias[6:9])

    @property
    def velocity_bias_ned_m_s(self) -> np.ndarray:
        """(3,) constant velocity bias of LOCAL_POSITION_NED (m/s), read-only."""
        return _ro(self._bias[9:12])

    @property
    def accel_bias_frd_m_s2(self) -> np.ndarray:
        """(3,) constant accelerometer bias (m/s²), read-only."""
        return _ro(self._bias[12:15])

    @property
    def gyro_bias_frd_rad_s(self) -> np.ndarray:
        """(3,) constant gyro bias (rad/s), read-only."""
        return _ro(self._bias[15:18])

    @property
    def next_sample_s(self) -> float:
        """:meth:`poll` takes no sample for ``t_s`` below this. A caller may skip the polls
        before it and poll once later: the samples released meanwhile come then, in the
        same order (release time, then the order taken), and none was taken late."""
        if not self._started:
            return -math.inf
        return min(self._next_sample) - _TIME_EPS_S

    @property
    def pending(self) -> int:
        """Samples taken but not yet released."""
        return len(self._queue)

    # ---- the hot path ----------------------------------------------------------------------
    def poll(self, t_s: float, state: RigidBodyState | Callable[[], RigidBodyState],
             out: PlantOutput | Callable[[], PlantOutput]) -> list[Measurement]:
        """Take the samples due by ``t_s`` from the truth and return those released by ``t_s``.

        ``state`` and ``out`` are the truth at ``t_s``, or zero-argument callables returning
        them, called only when a sample that needs them is taken (so a caller need not build
        objects nobody reads). Returned in release order (ties: in the order taken, IMU
        before ATTITUDE before LOCAL_POSITION). Arrays are fresh.
        """
        def kinematics() -> list[float]:
            st = state() if callable(state) else state
            return [*st.pos_ned_m.tolist(), *st.vel_ned_m_s.tolist(), *st.q_wxyz.tolist(),
                    *st.omega_frd_rad_s.tolist()]

        def specific_force() -> tuple[float, float, float]:
            o = out() if callable(out) else out
            f = o.specific_force_frd_m_s2.tolist()
            return f[0], f[1], f[2]

        return self.poll_flat(t_s, kinematics, specific_force)

    def poll_flat(self, t_s: float, kinematics: Callable[[], Sequence[float]],
                  specific_force: Callable[[], Sequence[float]]) -> list[Measurement]:
        """:meth:`poll` on the truth as floats (the simulation's hot path: no state or output
        objects built): ``kinematics()`` returns position (m), velocity (m/s) NED, q_wxyz and
        ω_FRD (rad/s), 13 floats; ``specific_force()`` the 3 floats (m/s², FRD). Each is
        called at most once, and only if a sample that needs it is taken."""
        if t_s < self._next_event:
            return []
        if not self._started:
            self._start(t_s)
        t_due = t_s + _TIME_EPS_S
        q = self._queue
        nxt = self._next_sample
        truth: list = [None, None]  # kinematics, specific force: fetched once, if needed
        for i in range(3):
            while nxt[i] <= t_due:
                t_k = nxt[i]
                if truth[0] is None:
                    truth[0] = kinematics()
                if i == 0 and truth[1] is None:
                    truth[1] = specific_force()
                meas = self._take(i, t_k, truth[0], truth[1])
                heapq.heappush(q, (t_k + self._latency[i], self._seq, meas))
                self._seq += 1
                self._k[i] += 1
                nxt[i] = self._k[i] / self._rates[i]
        released: list[Measurement] = []
        while q and q[0][0] <= t_due:
            released.append(heapq.heappop(q)[2])
        nearest = min(nxt)
        if q and q[0][0] < nearest:
            nearest = q[0][0]
        self._next_event = nearest - _TIME_EPS_S
        return released

    def _start(self, t_s: float) -> None:
        # The grids begin at the first grid point at or after the first poll (t may be < 0
        # during a pre-roll); the first sample of every sensor uses its stream's first row.
        for i, rate in enumerate(self._rates):
            self._k[i] = math.ceil((t_s - _TIME_EPS_S) * rate)
            self._next_sample[i] = self._k[i] / rate
        self._started = True

    def _take(self, i: int, t_k: float, y: Sequence[float],
              sf: Sequence[float] | None) -> Measurement:
        """Sensor ``i``'s sample at ``t_k`` of the truth ``y`` (p, v, q, ω: 13 floats) and
        ``sf`` (the specific force; the IMU only). Scalar adds: the same IEEE sums as numpy's
        array ones, without the per-call cost."""
        if i == 0:
            assert sf is not None
            n0, n1, n2, n3, n4, n5 = self._imu.next().tolist()
            return build_imu_sample(t_k, np.array((sf[0] + n0, sf[1] + n1, sf[2] + n2)),
                                    np.array((y[10] + n3, y[11] + n4, y[12] + n5)))
        if i == 1:
            n0, n1, n2, n3, n4, n5 = self._att.next().tolist()
            roll, pitch, yaw = quat_to_euler_floats(y[6], y[7], y[8], y[9])
            return build_attitude_sample(
                t_k, np.array((_wrap(roll + n0), pitch + n1, _wrap(yaw + n2))),
                np.array((y[10] + n3, y[11] + n4, y[12] + n5)))
        n0, n1, n2, n3, n4, n5 = self._pos.next().tolist()
        return build_position_sample(t_k, np.array((y[0] + n0, y[1] + n1, y[2] + n2)),
                                     np.array((y[3] + n3, y[4] + n4, y[5] + n5)))


def config_to_dict(config: SensorConfig) -> dict[str, Any]:
    """Inverse of :func:`sensor_config_from_dict` (for logging the run's configuration)."""
    out: dict[str, Any] = {name: dataclasses.asdict(getattr(config, name)) for name in _SECTIONS}
    out["noise_scale"] = config.noise_scale
    return out
