"""Closed-loop error dynamics of the NDOB loops and the ultimate bounds their gains imply.

Per axis, with the observer error d̃ = d − d̂ (d̃̇ = ḋ − k_o d̃), both loops obey

    ż1 = −k_a z1 + z2,   ż2 = −z1 − k_b z2 + d̃            (position: k_a=K1, k_b=K2, k_o=K_p;
                                                            attitude: K3, K4, K_η)

Two bounds on limsup |z1| for |ḋ| ≤ d1 (docs/theory.md):

* Lyapunov (the paper's argument made explicit): V = ½(z1² + z2² + d̃²) gives
  V̇ ≤ −σ V + ½ d1² with σ = 2 min(k_a, k_b − ½, k_o − 1), so |z1| ≤ d1 / √σ;
* peak-to-peak (L1 norm of the impulse response from ḋ to z1): |z1| ≤ ‖h‖₁ d1, the tight
  bound for the worst ḋ of that size; ``noise_gain`` is the same for a bounded, not
  differentiable, disturbance d itself (the band-limited noise).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy import signal

if TYPE_CHECKING:
    from companion.control.ndob import NdobGains


def error_matrix(k_a: float, k_b: float, k_o: float) -> np.ndarray:
    """A (3×3) of x = [z1, z2, d̃] with ẋ = A x + [0, 0, 1]ᵀ ḋ."""
    return np.array([[-k_a, 1.0, 0.0], [-1.0, -k_b, 1.0], [0.0, 0.0, -k_o]])


def lyapunov_sigma(k_a: float, k_b: float, k_o: float) -> float:
    """σ of V̇ ≤ −σV + ½ d1² (needs k_b > ½, k_o > 1 to be positive)."""
    return 2.0 * min(k_a, k_b - 0.5, k_o - 1.0)


def lyapunov_bound(k_a: float, k_b: float, k_o: float, d1: float) -> float:
    """limsup |z1| ≤ d1/√σ (inf if σ ≤ 0)."""
    s = lyapunov_sigma(k_a, k_b, k_o)
    return d1 / math.sqrt(s) if s > 0 else math.inf


def _l1_norm(num: list[float], den: np.ndarray, t_end: float) -> float:
    t = np.linspace(0.0, t_end, 200001)
    _, h = signal.impulse((num, den), T=t)
    return float(np.trapezoid(np.abs(h), t))


def _den(k_a: float, k_b: float, k_o: float) -> np.ndarray:
    # (s + k_o) · ((s + k_a)(s + k_b) + 1)
    return np.polymul([1.0, k_o], [1.0, k_a + k_b, k_a * k_b + 1.0])


def peak_gain(k_a: float, k_b: float, k_o: float) -> float:
    """‖h‖₁ from ḋ to z1: sup |z1| over all |ḋ| ≤ 1 (units: s³ for position)."""
    slowest = min(k_o, 0.5 * (k_a + k_b))
    return _l1_norm([1.0], _den(k_a, k_b, k_o), 40.0 / slowest)


def noise_gain(k_a: float, k_b: float, k_o: float) -> float:
    """‖h‖₁ from d to z1 (transfer s/(s+k_o) / ((s+k_a)(s+k_b)+1)): sup |z1| for |d| ≤ 1."""
    slowest = min(k_o, 0.5 * (k_a + k_b))
    return _l1_norm([1.0, 0.0], _den(k_a, k_b, k_o), 40.0 / slowest)


def step_peak(k_a: float, k_b: float, k_o: float, step: float) -> float:
    """Peak |z1| after a step of size ``step`` in d from equilibrium (d̃(0) = step)."""
    slowest = min(k_o, 0.5 * (k_a + k_b))
    t = np.linspace(0.0, 40.0 / slowest, 100001)
    a = error_matrix(k_a, k_b, k_o)
    sys = signal.StateSpace(a, np.zeros((3, 1)), np.array([[1.0, 0.0, 0.0]]), np.zeros((1, 1)))
    _, y, _ = signal.lsim(sys, np.zeros_like(t), t, X0=[0.0, 0.0, step])
    return float(np.max(np.abs(y)))


def paper_bounds_table(gains: NdobGains | None = None) -> str:
    """The bounds of docs/theory.md §4 for ``gains`` (default: the code's defaults) and the
    `paper` disturbance profile (reading 1, noise σ = 0.05)."""
    from companion.control.ndob import NdobGains

    g = NdobGains() if gains is None else gains
    pi = math.pi
    ddp = np.array([0.06 * pi + 0.4 * pi, 0.05 * pi + 0.5 * pi, 0.07 * pi + 0.3 * pi])
    dde = np.array([0.05 * pi + 0.4 * pi, 0.03 * pi + 0.4 * pi, 0.05 * pi + 0.3 * pi])
    noise = 3 * 0.05 * math.sqrt(3.0)
    step_p, step_e = math.sqrt(2**2 + 2**2 + 3**2), math.sqrt(3 * 0.9**2)
    rows = [
        ("position, from d_p'", an_row(g.k1, g.k2, g.kp, float(np.linalg.norm(ddp)))),
        ("attitude, from d_eta'", an_row(g.k3, g.k4, g.keta, float(np.linalg.norm(dde)))),
    ]
    out = [f"{'loop':<24}{'sigma':>8}{'Lyapunov':>12}{'L1 bound':>12}"]
    for name, (sig, lyap, l1) in rows:
        out.append(f"{name:<24}{sig:>8.1f}{lyap:>12.4g}{l1:>12.4g}")
    out.append(f"position noise (|w|<={noise:.3f}): {noise_gain(g.k1, g.k2, g.kp) * noise:.4g} m")
    out.append(f"attitude noise: {noise_gain(g.k3, g.k4, g.keta) * noise:.4g} rad")
    out.append(f"position step peak: {step_peak(g.k1, g.k2, g.kp, step_p):.4g} m")
    out.append(f"attitude step peak: {step_peak(g.k3, g.k4, g.keta, step_e):.4g} rad")
    return "\n".join(out)


def an_row(k_a: float, k_b: float, k_o: float, d1: float) -> tuple[float, float, float]:
    return (lyapunov_sigma(k_a, k_b, k_o), lyapunov_bound(k_a, k_b, k_o, d1),
            peak_gain(k_a, k_b, k_o) * d1)


if __name__ == "__main__":
    print(paper_bounds_table())
