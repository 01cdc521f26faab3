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

from companion.types import WrenchCommand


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

    @property
    def pinv(self) -> np.ndarray:
        """M† (N×4)."""
        return self._pinv

    def allocate(self, thrust_n: float, torque_frd_nm: np.ndarray) -> Allocation:
        """Rotor speeds for the requested collective thrust (N) and body torque (N·m)."""
        lo = self.omega_min_rad_s**2
        hi = self.omega_max_rad_s**2
        p = self._pinv
        rp = p[:, 1] * float(torque_frd_nm[0]) + p[:, 2] * float(torque_frd_nm[1])
        yaw = p[:, 3] * float(torque_frd_nm[2])
        base = self._thrust_share * thrust_n
        rp_min, rp_max = float(rp.min()), float(rp.max())
        spread = rp_max - rp_min
        rp_scale = 1.0
        if spread > hi - lo:
            rp_scale = (hi - lo) / spread
            rp = rp * rp_scale
            rp_min *= rp_scale
            rp_max *= rp_scale
        shifted = min(max(base, lo - rp_min), hi - rp_max)
        t = shifted + rp
        # Largest λ ∈ [0, 1] with lo ≤ t + λ·yaw ≤ hi on every rotor.
        lam = 1.0
        for ti, yi in zip(t.tolist(), yaw.tolist(), strict=True):
            if yi > 0.0:
                lam = min(lam, (hi - ti) / yi)
            elif yi < 0.0:
                lam = min(lam, (lo - ti) / yi)
        lam = max(lam, 0.0)
        omega_sq = np.clip(t + lam * yaw, lo, hi)
        w = self.effectiveness @ omega_sq
        return Allocation(
            omega_rad_s=np.sqrt(omega_sq),
            achieved=WrenchCommand(float(w[0]), w[1:4].copy()),
            rp_scale=rp_scale,
            yaw_scale=lam,
            thrust_shifted=not math.isclose(shifted, base, rel_tol=1e-12, abs_tol=1e-9),
        )

    def wrench_of(self, omega_rad_s: np.ndarray) -> WrenchCommand:
        """Steady-state wrench of the given rotor speeds."""
        w = self.effectiveness @ (np.asarray(omega_rad_s, dtype=float) ** 2)
        return WrenchCommand(float(w[0]), w[1:4].copy())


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


@dataclass(frozen=True)
class UnlimitedAllocator:
    """The paper's idealised actuators: the requested wrench is applied as is, without rotor
    limits. Rotor speeds are reported (from M†, negative squares shown as 0) for logs only."""

    effectiveness: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "_pinv", np.linalg.pinv(np.asarray(self.effectiveness, float)))

    def allocate(self, thrust_n: float, torque_frd_nm: np.ndarray) -> Allocation:
        w = np.array([thrust_n, torque_frd_nm[0], torque_frd_nm[1], torque_frd_nm[2]], float)
        omega_sq = self._pinv @ w
        return Allocation(
            omega_rad_s=np.sqrt(np.maximum(omega_sq, 0.0)),
            achieved=WrenchCommand(float(thrust_n), np.array(torque_frd_nm, dtype=float)),
            rp_scale=1.0,
            yaw_scale=1.0,
            thrust_shifted=False,
        )

    def wrench_of(self, omega_rad_s: np.ndarray) -> WrenchCommand:
        w = self.effectiveness @ (np.asarray(omega_rad_s, dtype=float) ** 2)
        return WrenchCommand(float(w[0]), w[1:4].copy())
