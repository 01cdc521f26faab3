"""Airframe description (geometry, rotors, mass properties) loaded from TOML files.

Shared by the companion (allocation needs the geometry and rotor limits of the real vehicle)
and the plant (its physics); it lives in `companion` because the companion flies without the
plant.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from companion.control.allocation import Allocator, MotorModel, UnlimitedAllocator
from companion.control.vehicle import VehicleModel
from companion.params import ConfigError

AIRFRAME_DIR = Path(__file__).parent / "airframes"


@dataclass(frozen=True)
class Airframe:
    """A multirotor with N rotors in one plane through the centre of mass.

    Rotor i sits at ``arm_length_m · [cos a_i, sin a_i, 0]`` (FRD) with azimuth ``a_i``; it pushes
    ``T_i = k_f ω_i²`` along −z_FRD and twists the body by ``spin_i · k_m · T_i`` about z_FRD,
    with ``spin_i = +1`` for a rotor spinning counter-clockwise seen from above.
    """

    name: str
    mass_kg: float
    inertia_kg_m2: np.ndarray  # (3,) diagonal of J, FRD
    arm_length_m: float
    azimuth_rad: np.ndarray  # (N,)
    spin: np.ndarray  # (N,) +1 ccw, −1 cw (seen from above)
    thrust_coeff_n_per_rad2_s2: float
    torque_coeff_m: float
    omega_min_rad_s: float
    omega_max_rad_s: float
    tau_up_s: float
    tau_down_s: float
    drag_linear_n_per_m_s: np.ndarray  # (3,)
    drag_quadratic_n_per_m2_s2: np.ndarray  # (3,)

    @property
    def n_rotors(self) -> int:
        return int(self.azimuth_rad.shape[0])

    @cached_property
    def rotor_pos_frd_m(self) -> np.ndarray:
        """(N, 3) rotor hub positions in FRD."""
        a = self.azimuth_rad
        return self.arm_length_m * np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)

    @cached_property
    def effectiveness(self) -> np.ndarray:
        """M (4×N): ``[f, τ_x, τ_y, τ_z] = M @ ω²``, the paper's M8 for N = 8."""
        kf = self.thrust_coeff_n_per_rad2_s2
        r = self.rotor_pos_frd_m
        return kf * np.vstack(
            [
                np.ones(self.n_rotors),
                -r[:, 1],  # τ_x = y_i · (−T_i)
                r[:, 0],  # τ_y = −x_i · (−T_i)
                self.spin * self.torque_coeff_m,
            ]
        )

    @property
    def max_thrust_n(self) -> float:
        return self.n_rotors * self.thrust_coeff_n_per_rad2_s2 * self.omega_max_rad_s**2

    @property
    def hover_omega_rad_s(self) -> float:
        from companion.geometry import GRAVITY_M_S2

        return math.sqrt(
            self.mass_kg * GRAVITY_M_S2 / (self.n_rotors * self.thrust_coeff_n_per_rad2_s2)
        )


def _num(d: dict[str, Any], key: str, where: str, lo: float, hi: float) -> float:
    if key not in d:
        raise ConfigError(f"{where}: missing key {key!r}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ConfigError(f"{where}.{key}: expected a finite number, got {v!r}")
    if not lo <= v <= hi:
        raise ConfigError(f"{where}.{key} = {v!r}: must be in [{lo:g}, {hi:g}]")
    return float(v)


def _vec(
    d: dict[str, Any], key: str, where: str, n: int | None, lo: float, hi: float
) -> np.ndarray:
    if key not in d:
        raise ConfigError(f"{where}: missing key {key!r}")
    v = d[key]
    if not isinstance(v, list) or (n is not None and len(v) != n):
        raise ConfigError(f"{where}.{key}: expected a list of {n or 'N'} numbers, got {v!r}")
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise ConfigError(f"{where}.{key}[{i}]: expected a finite number, got {x!r}")
        if not lo <= x <= hi:
            raise ConfigError(f"{where}.{key}[{i}] = {x!r}: must be in [{lo:g}, {hi:g}]")
    return np.array(v, dtype=float)


def airframe_from_dict(d: dict[str, Any], source: str) -> Airframe:
    """Validate a parsed airframe table; every error names ``source`` and the field."""
    allowed = {"name", "mass_kg", "inertia_kg_m2", "arm_length_m", "rotors", "drag"}
    unknown = set(d) - allowed
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {sorted(unknown)}")
    rot = d.get("rotors")
    if not isinstance(rot, dict):
        raise ConfigError(f"{source}: missing table [rotors]")
    drag = d.get("drag", {})
    w = f"{source} [rotors]"
    az = _vec(rot, "azimuth_deg", w, None, -360.0, 360.0)
    if not 4 <= len(az) <= 12:
        raise ConfigError(f"{w}.azimuth_deg: 4 to 12 rotors supported, got {len(az)}")
    spin_raw = rot.get("spin")
    if not isinstance(spin_raw, list) or len(spin_raw) != len(az) or any(
        s not in ("ccw", "cw") for s in spin_raw
    ):
        raise ConfigError(f"{w}.spin: expected {len(az)} entries of \"ccw\" or \"cw\"")
    omega_min = _num(rot, "omega_min_rad_s", w, 0.0, 1e4)
    omega_max = _num(rot, "omega_max_rad_s", w, 1.0, 1e4)
    if omega_max <= omega_min:
        raise ConfigError(f"{w}: omega_max_rad_s must exceed omega_min_rad_s")
    af = Airframe(
        name=str(d.get("name", Path(source).stem)),
        mass_kg=_num(d, "mass_kg", source, 0.05, 100.0),
        inertia_kg_m2=_vec(d, "inertia_kg_m2", source, 3, 1e-6, 100.0),
        arm_length_m=_num(d, "arm_length_m", source, 0.01, 5.0),
        azimuth_rad=np.deg2rad(az),
        spin=np.array([1.0 if s == "ccw" else -1.0 for s in spin_raw]),
        thrust_coeff_n_per_rad2_s2=_num(rot, "thrust_coeff_n_per_rad2_s2", w, 1e-9, 1e-2),
        torque_coeff_m=_num(rot, "torque_coeff_m", w, 0.0, 1.0),
        omega_min_rad_s=omega_min,
        omega_max_rad_s=omega_max,
        tau_up_s=_num(rot, "tau_up_s", w, 1e-4, 1.0),
        tau_down_s=_num(rot, "tau_down_s", w, 1e-4, 1.0),
        drag_linear_n_per_m_s=_vec(drag, "linear_n_per_m_s", f"{source} [drag]", 3, 0.0, 100.0)
        if "linear_n_per_m_s" in drag else np.zeros(3),
        drag_quadratic_n_per_m2_s2=_vec(
            drag, "quadratic_n_per_m2_s2", f"{source} [drag]", 3, 0.0, 100.0
        ) if "quadratic_n_per_m2_s2" in drag else np.zeros(3),
    )
    if np.linalg.matrix_rank(af.effectiveness) < 4:
        raise ConfigError(f"{source}: rotor layout cannot produce independent thrust, roll, "
                          "pitch and yaw (effectiveness matrix rank < 4)")
    if af.max_thrust_n <= af.mass_kg * 9.81:
        raise ConfigError(f"{source}: maximum thrust {af.max_thrust_n:.2f} N cannot lift "
                          f"{af.mass_kg} kg")
    return af


def load_airframe(name_or_path: str | Path) -> Airframe:
    """Load a shipped airframe by name (``"octo_x"``) or a TOML file by path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = AIRFRAME_DIR / f"{name_or_path}.toml"
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        shipped = ", ".join(sorted(p.stem for p in AIRFRAME_DIR.glob("*.toml")))
        raise ConfigError(f"airframe {name_or_path!r} not found (shipped: {shipped})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return airframe_from_dict(data, str(path))


def vehicle_model(af: Airframe) -> VehicleModel:
    """The controllers' view of this airframe (mass, inertia, thrust range)."""
    t_min = af.n_rotors * af.thrust_coeff_n_per_rad2_s2 * af.omega_min_rad_s**2
    return VehicleModel.from_numbers(af.mass_kg, af.inertia_kg_m2, af.max_thrust_n, t_min,
                                     source=af.name)


def allocator(af: Airframe, actuators: str = "rotors") -> Allocator | UnlimitedAllocator:
    """Pseudo-inverse allocator over this airframe's rotors and speed limits; for the
    ``ideal`` actuators, the paper's unlimited pass-through."""
    if actuators == "ideal":
        return UnlimitedAllocator(af.effectiveness)
    return Allocator(af.effectiveness, af.omega_min_rad_s, af.omega_max_rad_s)


def motor_model(af: Airframe, actuators: str) -> MotorModel:
    """The motor lag the companion should assume: none for the ``ideal`` actuators."""
    if actuators == "ideal":
        return MotorModel()
    return MotorModel(af.tau_up_s, af.tau_down_s)
