"""Control allocation for a symmetric multirotor (the paper's Step 4, octocopter-X M8).

``[f, τx, τy, τz] = M @ ω²`` with M (4×N) the effectiveness matrix; the paper inverts it with
the pseudo-inverse, ``ω² = M† [f, τ]``. M† can ask for negative or too-large squared speeds,
so the result is desaturated with a fixed priority, highest first:

1. roll/pitch torque — the vehicle must stay upright; scaled down only if even the full
   rotor range cannot produce it;
2. collective thrust — shifted (up or down) only as far as needed to make room for 1;
3. yaw torque — gets whatever room remains (scaled by λ ∈ [0, 1]); it "gives way first".

A final clip to [ω_min², ω_max²] guards against rounding. ``achieved`` is what the clipped rotor
speeds really produce (M @ ω²); that, not the request, is what the observers must be fed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.types import WrenchCommand, build_wrench


@dataclass(frozen=True, slots=True)
class Allocation:
    """Result of one allocation: rotor speeds and the wrench they produce."""

    omega_rad_s: np.ndarray  # (N,) commanded rotor speeds
    achieved: WrenchCommand  # steady-state wrench of those speeds
    rp_scale: float  # 1.0 unless roll/pitch had to be reduced
    yaw_scale: float  # share of the yaw request that fitted (λ)
    thrust_shifted: bool  # collective thrust moved to make room for roll/pitch


@dataclass(frozen=True)
class Allocator:
    """Pseudo-inverse allocation with roll/pitch > thrust > yaw priority (module docstring).

    ``effectiveness`` (4×N) maps squared rotor speeds (rad²/s²) to ``[f N, τx, τy, τz N·m]``.
    Requires a symmetric layout: every rotor carries the same share of collective thrust.
    """

    effectiveness: np.ndarray
    omega_min_rad_s: float
    omega_max_rad_s: float
    _pinv: np.ndarray = field(init=False, repr=False)
    _thrust_share: float = field(init=False, repr=False)
    # Hot-path copies (Python floats: numpy's per-call overhead dominates on 8-vectors).
    _cols: tuple = field(init=False, repr=False, compare=False)  # M† columns τx, τy, τz
    _lo: float = field(init=False, repr=False, compare=False)  # ω_min²
    _hi: float = field(init=False, repr=False, compare=False)  # ω_max²

    def __post_init__(self) -> None:
        m = np.asarray(self.effectiveness, dtype=float)
        if m.ndim != 2 or m.shape[0] != 4 or m.shape[1] < 4:
            raise ValueError(f"effectiveness must be 4×N with N ≥ 4, got {m.shape}")
        if not 0.0 <= self.omega_min_rad_s < self.omega_max_rad_s:
            raise ValueError("need 0 ≤ omega_min_rad_s < omega_max_rad_s")
        pinv = np.linalg.pinv(m)
        share = pinv[:, 0]
        if not np.allclose(share, share[0], rtol=1e-9, atol=0.0) or share[0] <= 0:
            raise ValueError("allocator needs a symmetric layout (uniform thrust column of M†)")
        object.__setattr__(self, "effectiveness", m)
        object.__setattr__(self, "_pinv", pinv)
        object.__setattr__(self, "_thrust_share", float(share[0]))
        object.__setattr__(self, "_cols", tuple(tuple(c) for c in pinv[:, 1:4].T.tolist()))
        object.__setattr__(self, "_lo", float(self.omega_min_rad_s) ** 2)
        object.__setattr__(self, "_hi", float(self.omega_max_rad_s) ** 2)

    @property
    def pinv(self) -> np.ndarray:
        """M† (N×4)."""
        return self._pinv

    def allocate(self, thrust_n: float, torque_frd_nm: np.ndarray) -> Allocation:
        """Rotor speeds for the requested collective thrust (N) and body torque (N·m)."""
        tx, ty, tz = _floats3(torque_frd_nm)
        lo, hi = self._lo, self._hi
        p1, p2, p3 = self._cols
        # Python floats over the N rotors, and comparisons rather than min()/max() calls in the
        # loops (each builtin call costs ~0.1 µs); NaN behaves as with np.clip.
        rp = [a * tx + b * ty for a, b in zip(p1, p2, strict=True)]
        base = self._thrust_share * float(thrust_n)
        rp_min, rp_max = min(rp), max(rp)
        spread = rp_max - rp_min
        rp_scale = 1.0
        if spread > hi - lo:
            rp_scale = (hi - lo) / spread
            rp = [r * rp_scale for r in rp]
            rp_min *= rp_scale
            rp_max *= rp_scale
        shifted = min(max(base, lo - rp_min), hi - rp_max)
        # Usual case first: the whole yaw request fits (λ = 1, and the clip changes nothing).
        lam = 1.0
        sq = [shifted + r + c * tz for r, c in zip(rp, p3, strict=True)]
        if not (min(sq) >= lo and max(sq) <= hi):
            # Largest λ ∈ [0, 1] with lo ≤ t + λ·yaw ≤ hi on every rotor (t = shifted + rp).
            for r, c in zip(rp, p3, strict=True):
                yi = c * tz
                if yi > 0.0:
                    q = (hi - (shifted + r)) / yi
                    if q < lam:
                        lam = q
                elif yi < 0.0:
                    q = (lo - (shifted + r)) / yi
                    if q < lam:
                        lam = q
            if lam < 0.0:
                lam = 0.0
            # The final clip guards against rounding.
            sq = [lo if (v := shifted + r + lam * (c * tz)) < lo else (hi if v > hi else v)
                  for r, c in zip(rp, p3, strict=True)]
        omega_sq = np.array(sq)
        f, mx, my, mz = (self.effectiveness @ omega_sq).tolist()
        return Allocation(
            np.sqrt(omega_sq),
            WrenchCommand(f, np.array((mx, my, mz))),
            rp_scale,
            lam,
            not math.isclose(shifted, base, rel_tol=1e-12, abs_tol=1e-9),
        )

    def wrench_of(self, omega_rad_s: np.ndarray) -> WrenchCommand:
        """Steady-state wrench of the given rotor speeds."""
        return _wrench_of(self.effectiveness, omega_rad_s)


@dataclass(frozen=True, slots=True)
class MotorModel:
    """First-order rotor-speed lag the companion assumes (0 s = instantaneous, ideal actuators)."""

    tau_up_s: float = 0.0
    tau_down_s: float = 0.0

    @property
    def instantaneous(self) -> bool:
        return self.tau_up_s <= 0.0 and self.tau_down_s <= 0.0

    def predict(self, omega_rad_s: np.ndarray, cmd_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
        """Rotor speeds after ``dt_s`` of the held command (exact exponential per rotor)."""
        if self.instantaneous:
            return cmd_rad_s.copy()
        a_up = math.exp(-dt_s / self.tau_up_s) if self.tau_up_s > 0 else 0.0
        a_dn = math.exp(-dt_s / self.tau_down_s) if self.tau_down_s > 0 else 0.0
        a = np.where(cmd_rad_s >= omega_rad_s, a_up, a_dn)
        return cmd_rad_s + (omega_rad_s - cmd_rad_s) * a

    def coefficients(self, dt_s: float) -> tuple[float, float]:
        """(a_up, a_down): ``ω(dt) = cmd + (ω0 − cmd)·a``, a_up where cmd ≥ ω0 (as predict)."""
        a_up = math.exp(-dt_s / self.tau_up_s) if self.tau_up_s > 0 else 0.0
        a_dn = math.exp(-dt_s / self.tau_down_s) if self.tau_down_s > 0 else 0.0
        return a_up, a_dn


@dataclass(frozen=True)
class UnlimitedAllocator:
    """The paper's idealised actuators: the requested wrench is applied as is, without rotor
    limits. Rotor speeds are reported (from M†, negative squares shown as 0) for logs only."""

    effectiveness: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "_pinv", np.linalg.pinv(np.asarray(self.effectiveness, float)))

    @property
    def pinv(self) -> np.ndarray:
        """M† (N×4)."""
        return self._pinv

    def allocate(self, thrust_n: float, torque_frd_nm: np.ndarray) -> Allocation:
        tx, ty, tz = _floats3(torque_frd_nm)
        f = float(thrust_n)
        omega_sq = self._pinv @ np.array((f, tx, ty, tz))
        return Allocation(
            omega_rad_s=np.sqrt(np.maximum(omega_sq, 0.0)),
            achieved=WrenchCommand(f, np.array((tx, ty, tz))),
            rp_scale=1.0,
            yaw_scale=1.0,
            thrust_shifted=False,
        )

    def wrench_of(self, omega_rad_s: np.ndarray) -> WrenchCommand:
        return _wrench_of(self.effectiveness, omega_rad_s)


def _wrench_of(effectiveness: np.ndarray, omega_rad_s: np.ndarray) -> WrenchCommand:
    """M ω²: the plant's motor path calls this at every control step. ``dot`` hands the
    product to the same BLAS gemv as ``@`` does for these arrays (the same result: the
    lockstep and in-process CSVs are byte-identical), with ~0.3 µs less overhead on 4×8."""
    w = effectiveness.dot(np.asarray(omega_rad_s, dtype=float) ** 2)
    return build_wrench(float(w[0]), w[1:4].copy())


def _floats3(v: np.ndarray) -> tuple[float, float, float]:
    """The three entries of a (3,) array or sequence as Python floats."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    return float(v[0]), float(v[1]), float(v[2])
