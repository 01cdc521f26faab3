"""External disturbances applied to the plant: the paper's test profile, wind and a water jet.

A disturbance model is built fully configured and exposes ``sample(t_s) -> ExternalInputs``,
a *pure function of time*: every random number is drawn at construction from the model's
seed, on a fixed sample grid covering ``[0, duration_s]``, and held between grid points
(zero-order hold, the way Simulink's Band-Limited White Noise block holds its output).
Past ``duration_s`` every model **holds its last grid value** (deterministic parts, such as
sinusoids, steps, gusts and valve ramps, keep being evaluated exactly). ``t_s < 0`` raises
ValueError. A grid point ``k·Ts`` is recognised within ``1e-6·Ts`` so that a physics clock
``n·dt`` which lands a rounding error short of it still selects sample ``k``.

Models (frames and units in each docstring):

* :class:`PaperProfile` — §3 of the paper: sinusoids + band-limited white noise + steps, in
  reading 1 ("acceleration": m/s² on v̇ and rad/s² on ω̇) or reading 2 ("literal": N and N·m),
  see ``/work/shared/paper/NOTES.md``.
* :class:`Wind` — air velocity in NED: mean + Dryden turbulence (MIL-F-8785C) + 1−cos gusts.
  It returns ``wind_ned_m_s`` only; the plant's drag model turns it into a force.
* :class:`WaterJet` — nozzle reaction force ``ρ Q v`` fixed in the body, with its torque
  ``r × F`` and a ramped valve schedule.
* :class:`Composite` — the sum of several models.

:func:`build_disturbance` builds them from scenario ``[[disturbance]]`` tables.
Returned arrays are fresh, except that fields a model never drives share one read-only zero
vector per model (writing into it raises, rather than corrupting later samples).
"""

from __future__ import annotations

import array
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, Self

import numpy as np
import scipy.linalg
import scipy.signal

from companion.params import ConfigError, ParamGroup, param, specs
from sitl_plant.physics import ZERO_EXTERNAL_VALUES, ExternalInputs

# A physics clock n·dt may land a rounding error below a grid point k·Ts; this tolerance
# (in units of samples) makes it select k rather than k − 1.
_GRID_EPS = 1e-6
_FT_PER_M = 1.0 / 0.3048


class Disturbance(Protocol):
    """Anything the plant can ask for external inputs at time ``t_s`` (s, ≥ 0)."""

    def sample(self, t_s: float) -> ExternalInputs: ...


# --------------------------------------------------------------------------------------------
# Configuration fields that ParamGroup's scalar ``param`` cannot express (vectors, flags,
# choices, lists). Each carries a ``check(value, where) -> normalised value`` in its metadata;
# ``_TableConfig`` runs them on construction, so a config object is always valid.
# --------------------------------------------------------------------------------------------


def _is_num(x: Any) -> bool:
    return not isinstance(x, bool) and isinstance(x, int | float)


def _check_number(x: Any, where: str, lo: float, hi: float, unit: str = "",
                  allow_inf: bool = False) -> float:
    if not _is_num(x):
        raise ConfigError(f"{where}: expected a number, got {x!r}")
    v = float(x)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ConfigError(f"{where}: must be finite, got {x!r}")
    if not lo <= v <= hi:
        raise ConfigError(f"{where} = {x!r}: must be in [{lo:g}, {hi:g}] {unit}".rstrip())
    return v


def _check_vec3(x: Any, where: str, lo: float, hi: float, unit: str) -> tuple[float, ...]:
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if not isinstance(x, list | tuple) or len(x) != 3:
        raise ConfigError(f"{where}: expected a list of 3 numbers in [{lo:g}, {hi:g}] {unit}, "
                          f"got {x!r}")
    return tuple(_check_number(c, f"{where}[{i}]", lo, hi, unit) for i, c in enumerate(x))


def _vec3(default: Sequence[float], lo: float, hi: float, unit: str, description: str) -> Any:
    def check(x: Any, where: str) -> tuple[float, ...]:
        return _check_vec3(x, where, lo, hi, unit)

    return dataclasses.field(default=tuple(float(c) for c in default),
                             metadata={"check": check, "unit": unit, "doc": description})


def _flag(default: bool, description: str) -> Any:
    def check(x: Any, where: str) -> bool:
        if not isinstance(x, bool):
            raise ConfigError(f"{where}: expected true or false, got {x!r}")
        return x

    return dataclasses.field(default=default, metadata={"check": check, "doc": description})


def _choice(default: str, choices: tuple[str, ...], description: str) -> Any:
    def check(x: Any, where: str) -> str:
        if x not in choices:
            allowed = ", ".join(repr(c) for c in choices)
            raise ConfigError(f"{where} = {x!r}: must be one of {allowed}")
        return x

    return dataclasses.field(default=default, metadata={"check": check, "doc": description})


def _custom(default: Any, check: Callable[[Any, str], Any], description: str) -> Any:
    return dataclasses.field(default=default, metadata={"check": check, "doc": description})


class _TableConfig(ParamGroup):
    """ParamGroup whose non-``param`` fields are validated by their ``check`` metadata."""

    def __post_init__(self) -> None:
        ParamGroup.__post_init__(self)
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            check = f.metadata.get("check")
            if check is not None:
                value = check(getattr(self, f.name), f"{type(self).__name__}.{f.name}")
                object.__setattr__(self, f.name, value)
        self._check_consistency(type(self).__name__)

    def _check_consistency(self, where: str) -> None:
        """Cross-field checks; ConfigError naming ``where``."""

    @classmethod
    def from_table(cls, table: Mapping[str, Any], where: str) -> Self:
        """Build from a scenario table; every error names ``where`` and the field."""
        by_field = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(table) - set(by_field))
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; "
                              f"allowed: {', '.join(by_field)}")
        kwargs: dict[str, Any] = {}
        for key, value in table.items():
            meta = by_field[key].metadata
            if "param" in meta:
                kwargs[key] = meta["param"].check(value, f"{where}.{key}")
            else:
                kwargs[key] = meta["check"](value, f"{where}.{key}")
        try:
            obj = cls(**kwargs)
        except ConfigError as exc:  # cross-field checks: add the table's location
            raise ConfigError(f"{where}: {exc}") from None
        obj._check_table_keys(table, where)
        return obj

    def _check_table_keys(self, table: Mapping[str, Any], where: str) -> None:
        """Keys that are valid alone but not in this combination; ConfigError."""


def _zero3() -> np.ndarray:
    z = np.zeros(3)
    z.flags.writeable = False
    return z


def _seed_sequence(seed: int | np.random.SeedSequence) -> np.random.SeedSequence:
    return seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)


def _grid_len(duration_s: float, sample_s: float) -> int:
    if not (math.isfinite(duration_s) and duration_s >= 0.0):
        raise ValueError(f"duration_s must be finite and ≥ 0, got {duration_s!r}")
    return int(math.floor(duration_s / sample_s + _GRID_EPS)) + 1


# --------------------------------------------------------------------------------------------
# 1. The paper's test profile
# --------------------------------------------------------------------------------------------

# Paper §3: rows x, y, z (d_p, NED) and φ, θ, ψ (d_η, FRD); columns are the coefficients of
# [sin(0.1πt), cos(0.1πt), sin(πt), cos(πt)].
PAPER_DP_COEFFS = ((0.6, 0.0, 0.0, 0.4), (0.0, 0.5, 0.5, 0.0), (0.7, 0.0, 0.0, 0.3))
PAPER_DETA_COEFFS = ((0.5, 0.0, 0.0, 0.4), (0.0, 0.3, 0.4, 0.0), (0.5, 0.0, 0.0, 0.3))
PAPER_SLOW_RAD_S = 0.1 * math.pi
PAPER_FAST_RAD_S = math.pi


@dataclass(frozen=True)
class PaperProfileConfig(_TableConfig):
    """Scenario keys of ``type = "paper"``. Units of d_p / d_η follow ``reading``.

    Band-limited white noise (the paper's w_n1..6, power unstated): each channel is an i.i.d.
    Gaussian with standard deviation ``noise_std_*`` drawn every ``noise_sample_s`` and held,
    i.e. Simulink's block with noise power ``std² · Ts`` (2.5e-5 unit²·s for the defaults
    0.05 and 0.01 s) and bandwidth ≈ 1/(2 Ts) = 50 Hz.
    """

    reading: str = _choice("acceleration", ("acceleration", "literal"),
                           "acceleration: m/s² and rad/s² (NOTES reading 1); literal: N, N·m")
    noise_std_p: float = param("DPAP_NSTD_P", 0.05, 0.0, 10.0, "m/s^2|N",
                               "std of w_n1..3 (band-limited white noise on d_p)")
    noise_std_eta: float = param("DPAP_NSTD_ETA", 0.05, 0.0, 10.0, "rad/s^2|N.m",
                                 "std of w_n4..6 (band-limited white noise on d_eta)")
    noise_sample_s: float = param("DPAP_NOISE_TS", 0.01, 1e-4, 1.0, "s",
                                  "sample (hold) time of the band-limited white noise")
    step_time_s: float = param("DPAP_STEP_T", 5.0, 0.0, 1e5, "s", "time of the steps")
    scale: float = param("DPAP_SCALE", 1.0, 0.0, 100.0, "",
                         "multiplies the whole profile (Monte Carlo scaling)")
    step_p: tuple[float, ...] = _vec3((2.0, 2.0, 3.0), -100.0, 100.0, "m/s^2|N",
                                      "d_p step, NED")
    step_eta: tuple[float, ...] = _vec3((0.9, 0.9, 0.9), -100.0, 100.0, "rad/s^2|N.m",
                                        "d_eta step, FRD")
    sinusoids: bool = _flag(True, "include the sinusoids")
    noise: bool = _flag(True, "include the band-limited white noise")
    step: bool = _flag(True, "include the steps")


@dataclass(frozen=True, slots=True)
class PaperComponents:
    """The parts of one paper-profile sample (already scaled), for logging and tests."""

    sinusoid_p: np.ndarray  # (3,) NED
    noise_p: np.ndarray  # (3,) NED
    step_p: np.ndarray  # (3,) NED
    sinusoid_eta: np.ndarray  # (3,) FRD
    noise_eta: np.ndarray  # (3,) FRD
    step_eta: np.ndarray  # (3,) FRD


class PaperProfile:
    """The paper's §3 disturbances d_p (NED, on v̇) and d_η (FRD, on ω̇).

    ``d_p,x = 0.6 sin(0.1πt) + 0.4 cos(πt) + w_n1``,
    ``d_p,y = 0.5 cos(0.1πt) + 0.5 sin(πt) + w_n2``,
    ``d_p,z = 0.7 sin(0.1πt) + 0.3 cos(πt) + w_n3``;
    ``d_η,φ = 0.5 sin(0.1πt) + 0.4 cos(πt) + w_n4``,
    ``d_η,θ = 0.3 cos(0.1πt) + 0.4 sin(πt) + w_n5``,
    ``d_η,ψ = 0.5 sin(0.1πt) + 0.3 cos(πt) + w_n6``,
    plus ``step_p`` / ``step_eta`` for ``t ≥ step_time_s`` (Simulink Step semantics); the whole
    sum is multiplied by ``scale``. The z step of +3 is downward (NED, as printed).

    ``reading = "acceleration"``: d_p → ``accel_ned_m_s2`` (m/s²), d_η → ``ang_accel_frd_rad_s2``
    (rad/s²). ``"literal"``: d_p → ``force_ned_n`` (N), d_η → ``torque_frd_nm`` (N·m).
    The noise grid covers ``[0, duration_s]``; later times hold the last noise value.
    """

    def __init__(self, config: PaperProfileConfig | None = None, *,
                 seed: int | np.random.SeedSequence, duration_s: float) -> None:
        cfg = config if config is not None else PaperProfileConfig()
        self.config = cfg
        self.duration_s = float(duration_s)
        k = cfg.scale
        sin_on = k if cfg.sinusoids else 0.0
        self._cp = tuple(sin_on * c for row in PAPER_DP_COEFFS for c in row)
        self._ce = tuple(sin_on * c for row in PAPER_DETA_COEFFS for c in row)
        step_on = k if cfg.step else 0.0
        self._step_p = tuple(step_on * c for c in cfg.step_p)
        self._step_e = tuple(step_on * c for c in cfg.step_eta)
        self._step_t = cfg.step_time_s
        self._ts = cfg.noise_sample_s
        self._inv_ts = 1.0 / cfg.noise_sample_s
        n = _grid_len(self.duration_s, self._ts)
        self._n_last = n - 1
        # Always draw, so that toggling `noise` does not shift other random streams.
        white = np.random.default_rng(seed).standard_normal((n, 6))
        std = np.array([cfg.noise_std_p] * 3 + [cfg.noise_std_eta] * 3) * k
        self._has_noise = cfg.noise and bool(np.any(std > 0.0))
        noise = white * std if self._has_noise else np.zeros((n, 6))
        self._noise_p = np.ascontiguousarray(noise[:, :3])
        self._noise_e = np.ascontiguousarray(noise[:, 3:])
        self._noise_p.flags.writeable = False
        self._noise_e.flags.writeable = False
        # The same values, flat, read back as Python floats (8 bytes each): the hot path adds
        # scalars, not 3-vectors.
        self._noise_flat = array.array("d", noise.ravel().tolist()) if self._has_noise else None
        self._zero = _zero3()
        self._literal = cfg.reading == "literal"

    @property
    def noise_sequence(self) -> np.ndarray:
        """(N, 6) the held noise values [w_n1..w_n6] on the grid ``k · noise_sample_s``."""
        return np.hstack([self._noise_p, self._noise_e])

    def _index(self, t_s: float) -> int:
        if t_s < 0.0:
            raise ValueError(f"t_s must be ≥ 0, got {t_s!r}")
        k = int(t_s * self._inv_ts + _GRID_EPS)
        return k if k < self._n_last else self._n_last

    def _trig(self, t_s: float) -> tuple[float, float, float, float]:
        a = PAPER_SLOW_RAD_S * t_s
        b = PAPER_FAST_RAD_S * t_s
        return math.sin(a), math.cos(a), math.sin(b), math.cos(b)

    def sample(self, t_s: float) -> ExternalInputs:
        """External inputs at ``t_s`` (s): see the class docstring for fields and units."""
        px, py, pz, ex, ey, ez = self._profile(t_s)
        d_p = np.array((px, py, pz))
        d_e = np.array((ex, ey, ez))
        z = self._zero
        if self._literal:
            return ExternalInputs(force_ned_n=d_p, accel_ned_m_s2=z, force_frd_n=z,
                                  torque_frd_nm=d_e, ang_accel_frd_rad_s2=z, wind_ned_m_s=z)
        return ExternalInputs(force_ned_n=z, accel_ned_m_s2=d_p, force_frd_n=z,
                              torque_frd_nm=z, ang_accel_frd_rad_s2=d_e, wind_ned_m_s=z)

    def sample_values(self, t_s: float) -> tuple[float, ...]:
        """``sample(t_s).values()`` without building the arrays (the simulation's hot path)."""
        px, py, pz, ex, ey, ez = self._profile(t_s)
        if self._literal:
            return (px, py, pz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ex, ey, ez, 0.0, 0.0, 0.0,
                    0.0, 0.0, 0.0)
        return (0.0, 0.0, 0.0, px, py, pz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ex, ey, ez,
                0.0, 0.0, 0.0)

    def _profile(self, t_s: float) -> tuple[float, float, float, float, float, float]:
        """(d_p (3), d_η (3)) at ``t_s``, as floats."""
        if t_s < 0.0:
            raise ValueError(f"t_s must be ≥ 0, got {t_s!r}")
        k = int(t_s * self._inv_ts + _GRID_EPS)  # = _index(t_s), inlined: hot path
        if k > self._n_last:
            k = self._n_last
        a = PAPER_SLOW_RAD_S * t_s
        b = PAPER_FAST_RAD_S * t_s
        s1, c1, s2, c2 = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
        p, e = self._cp, self._ce
        px = p[0] * s1 + p[1] * c1 + p[2] * s2 + p[3] * c2
        py = p[4] * s1 + p[5] * c1 + p[6] * s2 + p[7] * c2
        pz = p[8] * s1 + p[9] * c1 + p[10] * s2 + p[11] * c2
        ex = e[0] * s1 + e[1] * c1 + e[2] * s2 + e[3] * c2
        ey = e[4] * s1 + e[5] * c1 + e[6] * s2 + e[7] * c2
        ez = e[8] * s1 + e[9] * c1 + e[10] * s2 + e[11] * c2
        if t_s >= self._step_t:
            sp, se = self._step_p, self._step_e
            px += sp[0]
            py += sp[1]
            pz += sp[2]
            ex += se[0]
            ey += se[1]
            ez += se[2]
        if self._noise_flat is not None:
            n1, n2, n3, n4, n5, n6 = self._noise_flat[6 * k:6 * k + 6]
            px += n1
            py += n2
            pz += n3
            ex += n4
            ey += n5
            ez += n6
        return px, py, pz, ex, ey, ez

    def components(self, t_s: float) -> PaperComponents:
        """The sinusoid, noise and step parts of :meth:`sample` (not on the hot path)."""
        k = self._index(t_s)
        trig = np.array(self._trig(t_s))
        on = t_s >= self._step_t
        return PaperComponents(
            sinusoid_p=np.array(self._cp).reshape(3, 4) @ trig,
            noise_p=self._noise_p[k].copy(),
            step_p=np.array(self._step_p) if on else np.zeros(3),
            sinusoid_eta=np.array(self._ce).reshape(3, 4) @ trig,
            noise_eta=self._noise_e[k].copy(),
            step_eta=np.array(self._step_e) if on else np.zeros(3),
        )


# --------------------------------------------------------------------------------------------
# 2. Wind: mean + Dryden turbulence + 1−cos gusts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Gust:
    """A discrete 1−cos gust: ``v = A/2 (1 − cos(2π (t − start_s)/duration_s))`` while on."""

    start_s: float
    duration_s: float
    amplitude_ned_m_s: tuple[float, float, float]


def _check_gusts(x: Any, where: str) -> tuple[Gust, ...]:
    if not isinstance(x, list | tuple):
        raise ConfigError(f"{where}: expected a list of gust tables, got {x!r}")
    out = []
    keys = {"start_s", "duration_s", "amplitude_ned_m_s"}
    for i, g in enumerate(x):
        w = f"{where}[{i}]"
        if isinstance(g, Gust):
            g = {"start_s": g.start_s, "duration_s": g.duration_s,
                 "amplitude_ned_m_s": list(g.amplitude_ned_m_s)}
        if not isinstance(g, Mapping):
            raise ConfigError(f"{w}: expected a table with keys {sorted(keys)}, got {g!r}")
        if set(g) != keys:
            raise ConfigError(f"{w}: expected exactly the keys {sorted(keys)}, got {sorted(g)}")
        out.append(Gust(
            start_s=_check_number(g["start_s"], f"{w}.start_s", 0.0, 1e5, "s"),
            duration_s=_check_number(g["duration_s"], f"{w}.duration_s", 0.01, 1e3, "s"),
            amplitude_ned_m_s=_check_vec3(g["amplitude_ned_m_s"], f"{w}.amplitude_ned_m_s",
                                          -50.0, 50.0, "m/s"),  # type: ignore[arg-type]
        ))
    return tuple(out)


_EXPLICIT_DRYDEN = ("sigma_u_m_s", "sigma_v_m_s", "sigma_w_m_s",
                    "length_u_m", "length_v_m", "length_w_m")
_ALTITUDE_DRYDEN = ("altitude_m", "wind_speed_6m_m_s")


@dataclass(frozen=True)
class WindConfig(_TableConfig):
    """Scenario keys of ``type = "wind"``.

    ``turbulence = "altitude"``: σ and L from MIL-F-8785C's low-altitude model (altitude and
    the wind speed at 6 m / 20 ft); ``"explicit"``: the given ``sigma_*`` and ``length_*``;
    ``"off"``: no turbulence. Turbulence axes: u along the mean wind's horizontal direction
    (north if the mean wind is calm), v horizontal to its right, w down.
    """

    mean_ned_m_s: tuple[float, ...] = _vec3((0.0, 0.0, 0.0), -50.0, 50.0, "m/s",
                                            "mean wind (air velocity) in NED")
    turbulence: str = _choice("altitude", ("altitude", "explicit", "off"),
                              "how the Dryden σ and L are obtained")
    altitude_m: float = param("WIND_ALT", 5.0, 0.0, 304.8, "m",
                              "altitude for the low-altitude model (clamped to ≥ 10 ft)")
    wind_speed_6m_m_s: float = param("WIND_W20", 5.0, 0.0, 50.0, "m/s",
                                     "wind speed at 6 m (20 ft), sets σ_w = 0.1 W20")
    sigma_u_m_s: float = param("WIND_SIG_U", 1.0, 0.0, 20.0, "m/s", "explicit σ_u")
    sigma_v_m_s: float = param("WIND_SIG_V", 1.0, 0.0, 20.0, "m/s", "explicit σ_v")
    sigma_w_m_s: float = param("WIND_SIG_W", 0.5, 0.0, 20.0, "m/s", "explicit σ_w")
    length_u_m: float = param("WIND_L_U", 100.0, 0.5, 5000.0, "m", "explicit L_u")
    length_v_m: float = param("WIND_L_V", 100.0, 0.5, 5000.0, "m", "explicit L_v")
    length_w_m: float = param("WIND_L_W", 10.0, 0.5, 5000.0, "m", "explicit L_w")
    airspeed_m_s: float = param("WIND_AIRSPD", math.pi, 0.0, 100.0, "m/s",
                                "airspeed V of the shaping filters (max(V, 1) is used)")
    sample_s: float = param("WIND_TS", 0.01, 1e-4, 1.0, "s",
                            "turbulence grid (exact discretisation, held between points)")
    scale: float = param("WIND_SCALE", 1.0, 0.0, 100.0, "", "multiplies mean, turbulence, gusts")
    gusts: tuple[Gust, ...] = _custom((), _check_gusts,
                                      "list of {start_s, duration_s, amplitude_ned_m_s}")

    def _check_table_keys(self, table: Mapping[str, Any], where: str) -> None:
        unused = {"altitude": _EXPLICIT_DRYDEN, "explicit": _ALTITUDE_DRYDEN,
                  "off": _EXPLICIT_DRYDEN + _ALTITUDE_DRYDEN}[self.turbulence]
        bad = sorted(set(table) & set(unused))
        if bad:
            raise ConfigError(f"{where}: key(s) {', '.join(bad)} have no effect with "
                              f"turbulence = {self.turbulence!r}")


def dryden_low_altitude(altitude_m: float, wind_speed_6m_m_s: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """MIL-F-8785C low-altitude Dryden intensities σ (m/s) and length scales L (m), (u, v, w).

    With h in ft clamped to [10, 1000]: ``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2``,
    ``σ_w = 0.1 W20``, ``σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4``.
    """
    h_ft = min(max(altitude_m * _FT_PER_M, 10.0), 1000.0)
    base = 0.177 + 0.000823 * h_ft
    l_uv_m = h_ft / base**1.2 / _FT_PER_M
    l_w_m = h_ft / _FT_PER_M
    sigma_w = 0.1 * wind_speed_6m_m_s
    sigma_uv = sigma_w / base**0.4
    return np.array([sigma_uv, sigma_uv, sigma_w]), np.array([l_uv_m, l_uv_m, l_w_m])


def dryden_filter(sigma_m_s: float, length_m: float, airspeed_m_s: float, axis: str
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator (descending powers of s) of a MIL-F-8785C Dryden filter.

    Driven by white noise of two-sided intensity π (the convention under which the output
    variance is σ²): ``H_u = σ √(2L/(πV)) / (1 + (L/V)s)``,
    ``H_v = H_w = σ √(L/(πV)) (1 + √3 (L/V)s) / (1 + (L/V)s)²``.
    """
    v = max(airspeed_m_s, 1.0)
    tau = length_m / v
    if axis == "u":
        return np.array([sigma_m_s * math.sqrt(2.0 * tau / math.pi)]), np.array([tau, 1.0])
    gain = sigma_m_s * math.sqrt(tau / math.pi)
    return (np.array([gain * math.sqrt(3.0) * tau, gain]),
            np.array([tau * tau, 2.0 * tau, 1.0]))


def sample_dryden(num: np.ndarray, den: np.ndarray, dt_s: float, n: int,
                  rng: np.random.Generator) -> np.ndarray:
    """(n,) exact samples at ``k·dt_s`` of a stationary filtered white-noise process.

    The continuous filter (numerator/denominator in s, input intensity π) is discretised
    exactly for a stochastic input (Van Loan): ``x[k+1] = Φ x[k] + w[k]``, ``w ~ N(0, Q_d)``,
    ``y = C x``, started from the stationary covariance; so variance and autocorrelation at
    the sample points are the continuous process's, for any ``dt_s``.
    """
    a, b, c, d = scipy.signal.tf2ss(num, den)
    if np.any(d != 0.0):
        raise ValueError("Dryden filter must be strictly proper")
    nx = a.shape[0]
    qc = math.pi * (b @ b.T)
    m = np.zeros((2 * nx, 2 * nx))
    m[:nx, :nx] = -a
    m[:nx, nx:] = qc
    m[nx:, nx:] = a.T
    e = scipy.linalg.expm(m * dt_s)
    phi = e[nx:, nx:].T
    qd = phi @ e[:nx, nx:]
    qd = 0.5 * (qd + qd.T)
    p_inf = scipy.linalg.solve_continuous_lyapunov(a, -qc)
    p_inf = 0.5 * (p_inf + p_inf.T)
    g = _sqrt_psd(qd)
    x = _sqrt_psd(p_inf) @ rng.standard_normal(nx)
    white = rng.standard_normal((n, nx)) @ g.T
    y = np.empty(n)
    crow = c[0]
    for k in range(n):  # n ≈ duration/Ts; a few ms per 1000 samples
        y[k] = crow @ x
        x = phi @ x + white[k]
    return y


def _sqrt_psd(p: np.ndarray) -> np.ndarray:
    """G with G Gᵀ = P for a symmetric positive semi-definite P (eigen-decomposition)."""
    w, v = np.linalg.eigh(p)
    return v * np.sqrt(np.clip(w, 0.0, None))


class Wind:
    """Air velocity in NED, ``wind_ned_m_s = scale · (mean + Dryden turbulence + gusts)``.

    Turbulence: MIL-F-8785C Dryden shaping filters (see :func:`dryden_filter`), for the
    fixed airspeed ``max(airspeed_m_s, 1)`` as in MATLAB's Dryden block (frozen-field
    approximation: the vehicle's actual airspeed is not fed back), sampled exactly every
    ``sample_s`` (:func:`sample_dryden`) and held; beyond ``duration_s`` the last value is held.
    Only ``wind_ned_m_s`` is set; the plant's drag model turns it into a force.
    """

    def __init__(self, config: WindConfig | None = None, *,
                 seed: int | np.random.SeedSequence, duration_s: float) -> None:
        cfg = config if config is not None else WindConfig()
        self.config = cfg
        self.duration_s = float(duration_s)
        if cfg.turbulence == "altitude":
            sigma, length = dryden_low_altitude(cfg.altitude_m, cfg.wind_speed_6m_m_s)
        elif cfg.turbulence == "explicit":
            sigma = np.array([cfg.sigma_u_m_s, cfg.sigma_v_m_s, cfg.sigma_w_m_s])
            length = np.array([cfg.length_u_m, cfg.length_v_m, cfg.length_w_m])
        else:
            sigma, length = np.zeros(3), np.array([cfg.length_u_m, cfg.length_v_m,
                                                    cfg.length_w_m])
        self.sigma_uvw_m_s = sigma
        self.length_uvw_m = length
        self.airspeed_m_s = max(cfg.airspeed_m_s, 1.0)
        self._inv_ts = 1.0 / cfg.sample_s
        n = _grid_len(self.duration_s, cfg.sample_s)
        self._n_last = n - 1
        # One child stream per axis: changing σ of one axis leaves the others' noise alone.
        rngs = [np.random.default_rng(s) for s in _seed_sequence(seed).spawn(3)]
        uvw = np.zeros((n, 3))
        for i, axis in enumerate("uvw"):
            if sigma[i] > 0.0:
                num, den = dryden_filter(sigma[i], length[i], self.airspeed_m_s, axis)
                uvw[:, i] = sample_dryden(num, den, cfg.sample_s, n, rngs[i])
        mean = np.array(cfg.mean_ned_m_s)
        heading = math.atan2(mean[1], mean[0]) if math.hypot(mean[0], mean[1]) > 1e-9 else 0.0
        ch, sh = math.cos(heading), math.sin(heading)
        self.turbulence_axes_ned = np.array([[ch, sh, 0.0], [-sh, ch, 0.0], [0.0, 0.0, 1.0]])
        self._turbulence_uvw = uvw
        table = cfg.scale * (mean + uvw @ self.turbulence_axes_ned)
        table.flags.writeable = False
        self._table = table
        self._gusts = tuple(
            (g.start_s, g.start_s + g.duration_s, 2.0 * math.pi / g.duration_s,
             0.5 * cfg.scale * g.amplitude_ned_m_s[0], 0.5 * cfg.scale * g.amplitude_ned_m_s[1],
             0.5 * cfg.scale * g.amplitude_ned_m_s[2])
            for g in cfg.gusts
        )
        self._zero = _zero3()

    @property
    def turbulence_uvw_m_s(self) -> np.ndarray:
        """(N, 3) unscaled turbulence (u, v, w) on the grid ``k · sample_s``."""
        return self._turbulence_uvw.copy()

    def wind_ned_m_s(self, t_s: float) -> np.ndarray:
        """(3,) air velocity in NED at ``t_s`` (m/s); a fresh array."""
        if t_s < 0.0:
            raise ValueError(f"t_s must be ≥ 0, got {t_s!r}")
        k = int(t_s * self._inv_ts + _GRID_EPS)
        w = self._table[k if k < self._n_last else self._n_last].copy()
        for t0, t1, omega, ax, ay, az in self._gusts:
            if t0 <= t_s <= t1:
                f = 1.0 - math.cos(omega * (t_s - t0))
                w[0] += ax * f
                w[1] += ay * f
                w[2] += az * f
        return w

    def sample(self, t_s: float) -> ExternalInputs:
        """External inputs at ``t_s``: only ``wind_ned_m_s`` (m/s) is non-zero."""
        z = self._zero
        return ExternalInputs(force_ned_n=z, accel_ned_m_s2=z, force_frd_n=z, torque_frd_nm=z,
                              ang_accel_frd_rad_s2=z, wind_ned_m_s=self.wind_ned_m_s(t_s))


# --------------------------------------------------------------------------------------------
# 3. Water-jet reaction
# --------------------------------------------------------------------------------------------


def _check_valve(x: Any, where: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(x, list | tuple):
        raise ConfigError(f"{where}: expected a list of [open_s, close_s] pairs, got {x!r}")
    out: list[tuple[float, float]] = []
    for i, pair in enumerate(x):
        w = f"{where}[{i}]"
        if not isinstance(pair, list | tuple) or len(pair) != 2:
            raise ConfigError(f"{w}: expected [open_s, close_s], got {pair!r}")
        t_open = _check_number(pair[0], f"{w}[0]", 0.0, 1e5, "s")
        t_close = _check_number(pair[1], f"{w}[1]", 0.0, math.inf, "s", allow_inf=True)
        if t_close <= t_open:
            raise ConfigError(f"{w}: close_s = {t_close:g} must be > open_s = {t_open:g}")
        if out and t_open < out[-1][1]:
            raise ConfigError(f"{w}: open_s = {t_open:g} must be ≥ the previous close_s = "
                              f"{out[-1][1]:g} (intervals sorted, not overlapping)")
        out.append((t_open, t_close))
    return tuple(out)


def jet_force_n(flow_l_min: float, pressure_bar: float, density_kg_m3: float = 1000.0,
                velocity_coeff: float = 1.0) -> float:
    """Jet reaction magnitude ``F = ρ Q v``, ``v = c_v √(2 ΔP/ρ)`` (N).

    With ρ = 1000 and c_v = 1: ``F = Q √(2ρΔP) ≈ 0.2357 · Q[L/min] · √P[bar]``.
    """
    q_m3_s = flow_l_min / 60000.0
    v_m_s = velocity_coeff * math.sqrt(2.0 * pressure_bar * 1e5 / density_kg_m3)
    return density_kg_m3 * q_m3_s * v_m_s


@dataclass(frozen=True)
class WaterJetConfig(_TableConfig):
    """Scenario keys of ``type = "jet"``. The valve opens over ``ramp_s`` at each ``open_s``
    and closes over ``ramp_s`` from each ``close_s`` (``close_s`` may be ``inf``)."""

    flow_l_min: float = param("JET_FLOW", 3.0, 0.0, 100.0, "L/min", "nozzle flow rate Q")
    pressure_bar: float = param("JET_PRESS", 15.0, 0.0, 500.0, "bar", "nozzle pressure ΔP")
    density_kg_m3: float = param("JET_RHO", 1000.0, 500.0, 2000.0, "kg/m^3", "liquid density")
    velocity_coeff: float = param("JET_CV", 1.0, 0.5, 1.0, "",
                                  "nozzle velocity coefficient c_v (1 = ideal Bernoulli)")
    ramp_s: float = param("JET_RAMP", 0.3, 0.0, 5.0, "s", "valve opening/closing time")
    scale: float = param("JET_SCALE", 1.0, 0.0, 100.0, "", "multiplies force and torque")
    ramp_shape: str = _choice("cosine", ("cosine", "linear"),
                              "cosine: (1 − cos(π s))/2; linear: s, with s = elapsed/ramp_s")
    nozzle_axis_frd: tuple[float, ...] = _vec3((1.0, 0.0, 0.0), -1.0, 1.0, "",
                                               "jet direction in FRD (normalised)")
    nozzle_pos_frd_m: tuple[float, ...] = _vec3((0.3, 0.0, 0.1), -2.0, 2.0, "m",
                                                "nozzle position relative to the CoM, FRD")
    valve: tuple[tuple[float, float], ...] = _custom(((5.0, math.inf),), _check_valve,
                                                     "list of [open_s, close_s] intervals")

    def _check_consistency(self, where: str) -> None:
        if math.hypot(*self.nozzle_axis_frd) < 1e-6:
            raise ConfigError(f"{where}.nozzle_axis_frd: must be a non-zero vector")


class WaterJet:
    """Reaction of a water jet fixed to the body: force and torque in FRD.

    ``force_frd_n = −level(t) · F · a`` with ``a`` the unit nozzle axis (the jet leaves along
    +a, the vehicle is pushed along −a), ``F`` from :func:`jet_force_n` times ``scale``;
    ``torque_frd_nm = r × force_frd_n`` with ``r = nozzle_pos_frd_m``. ``level`` ∈ [0, 1] follows
    the valve schedule with ramps of ``ramp_s``. Deterministic (``seed`` unused).
    """

    def __init__(self, config: WaterJetConfig | None = None, *,
                 seed: int | np.random.SeedSequence = 0, duration_s: float = 0.0) -> None:
        cfg = config if config is not None else WaterJetConfig()
        self.config = cfg
        self.duration_s = float(duration_s)
        axis = np.array(cfg.nozzle_axis_frd)
        axis /= math.sqrt(float(axis @ axis))
        self.force_magnitude_n = cfg.scale * jet_force_n(
            cfg.flow_l_min, cfg.pressure_bar, cfg.density_kg_m3, cfg.velocity_coeff)
        f = -self.force_magnitude_n * axis
        r = cfg.nozzle_pos_frd_m
        tq = np.array([r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2],
                       r[0] * f[1] - r[1] * f[0]])
        self.full_force_frd_n = f
        self.full_torque_frd_nm = tq
        self.full_force_frd_n.flags.writeable = False
        self.full_torque_frd_nm.flags.writeable = False
        self._ramp = cfg.ramp_s
        self._inv_ramp = 1.0 / cfg.ramp_s if cfg.ramp_s > 0.0 else math.inf
        self._cosine = cfg.ramp_shape == "cosine"
        self._valve = cfg.valve
        self._zero = _zero3()
        z = self._zero
        self._off = ExternalInputs(force_ned_n=z, accel_ned_m_s2=z, force_frd_n=z,
                                   torque_frd_nm=z, ang_accel_frd_rad_s2=z, wind_ned_m_s=z)

    def _shape(self, s: float) -> float:
        """Ramp fraction for ``s`` = elapsed / ramp_s, 0 → 0 and ≥ 1 → 1."""
        if s >= 1.0:
            return 1.0
        if s <= 0.0:
            return 0.0
        return 0.5 * (1.0 - math.cos(math.pi * s)) if self._cosine else s

    def level(self, t_s: float) -> float:
        """Valve opening in [0, 1] at ``t_s`` (s)."""
        if t_s < 0.0:
            raise ValueError(f"t_s must be ≥ 0, got {t_s!r}")
        best = 0.0
        for t_open, t_close in self._valve:
            if t_s < t_open:
                break
            if t_s >= t_close + self._ramp:
                continue
            lvl = self._shape((t_s - t_open) * self._inv_ramp)
            if t_s > t_close:
                lvl *= 1.0 - self._shape((t_s - t_close) * self._inv_ramp)
            best = max(best, lvl)
        return best

    def sample(self, t_s: float) -> ExternalInputs:
        """External inputs at ``t_s``: ``force_frd_n`` (N) and ``torque_frd_nm`` (N·m)."""
        lvl = self.level(t_s)
        if lvl == 0.0:
            return self._off
        z = self._zero
        return ExternalInputs(force_ned_n=z, accel_ned_m_s2=z,
                              force_frd_n=self.full_force_frd_n * lvl,
                              torque_frd_nm=self.full_torque_frd_nm * lvl,
                              ang_accel_frd_rad_s2=z, wind_ned_m_s=z)


# --------------------------------------------------------------------------------------------
# 4. Composite and the scenario builder
# --------------------------------------------------------------------------------------------


class Composite:
    """The sum of several disturbance models (``ExternalInputs.zero()`` for none)."""

    def __init__(self, models: Sequence[Disturbance]) -> None:
        self.models = tuple(models)
        fast = [getattr(m, "sample_values", None) for m in self.models]
        self._fast = None if None in fast else tuple(fast)

    def sample_values(self, t_s: float) -> tuple[float, ...]:
        """``sample(t_s).values()``, without building arrays when there is no model or every
        model has this fast path (the simulation's hot path: the default scenario has no
        disturbance); the same IEEE sums, in the same order."""
        if self._fast is None:
            return self.sample(t_s).values()
        if not self._fast:
            if t_s < 0.0:
                raise ValueError(f"t_s must be ≥ 0, got {t_s!r}")
            return ZERO_EXTERNAL_VALUES
        total = self._fast[0](t_s)
        for f in self._fast[1:]:
            total = tuple([a + b for a, b in zip(total, f(t_s), strict=True)])
        return total

    def sample(self, t_s: float) -> ExternalInputs:
        """Sum of the models' samples at ``t_s``."""
        if not self.models:
            if t_s < 0.0:
                raise ValueError(f"t_s must be ≥ 0, got {t_s!r}")
            return ExternalInputs.zero()
        total = self.models[0].sample(t_s)
        for m in self.models[1:]:
            total = total + m.sample(t_s)
        return total


_MODELS: dict[str, tuple[type[_TableConfig], Callable[..., Disturbance]]] = {
    "paper": (PaperProfileConfig, PaperProfile),
    "wind": (WindConfig, Wind),
    "jet": (WaterJetConfig, WaterJet),
}


def build_disturbance(tables: Sequence[Mapping[str, Any]], *, seed: int, duration_s: float,
                      source: str) -> Disturbance:
    """Build the scenario's disturbances from its ``[[disturbance]]`` tables.

    Each table needs ``type`` (``"paper"``, ``"wind"`` or ``"jet"``); the other keys are the
    fields of the matching config class. Model ``i`` is seeded with child ``i`` of
    ``SeedSequence(seed)``, so adding a model does not change the others' noise. One model is
    returned as itself, several as a :class:`Composite`, none as an empty Composite.
    Raises ConfigError naming ``source``, the table index and the field.
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{source}: seed must be an integer ≥ 0, got {seed!r}")
    if not (isinstance(duration_s, int | float) and math.isfinite(duration_s)
            and duration_s >= 0):
        raise ConfigError(f"{source}: duration_s must be finite and ≥ 0, got {duration_s!r}")
    if not isinstance(tables, list | tuple):
        raise ConfigError(f"{source}: [[disturbance]] must be a list of tables")
    children = np.random.SeedSequence(seed).spawn(len(tables))
    models: list[Disturbance] = []
    for i, table in enumerate(tables):
        where = f"{source}: disturbance[{i}]"
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where}: expected a table, got {table!r}")
        kind = table.get("type")
        if kind not in _MODELS:
            raise ConfigError(f"{where}.type = {kind!r}: must be one of "
                              f"{', '.join(repr(k) for k in _MODELS)}")
        config_cls, model_cls = _MODELS[kind]
        rest = {k: v for k, v in table.items() if k != "type"}
        cfg = config_cls.from_table(rest, f"{where} (type {kind!r})")
        models.append(model_cls(cfg, seed=children[i], duration_s=float(duration_s)))
    return models[0] if len(models) == 1 else Composite(models)


def config_fields(cls: type[_TableConfig]) -> tuple[tuple[str, str, str], ...]:
    """``(field, unit, description)`` of a disturbance config class, for the docs."""
    out = []
    by_spec = {s.field: s for s in specs(cls)}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name in by_spec:
            s = by_spec[f.name]
            out.append((f.name, f"{s.unit} [{s.min:g}, {s.max:g}]", s.description))
        else:
            out.append((f.name, f.metadata.get("unit", ""), f.metadata.get("doc", "")))
    return tuple(out)
