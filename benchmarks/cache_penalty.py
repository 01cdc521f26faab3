#!/usr/bin/env python3
"""What cold caches cost inside the loop: the EKF kernel timed in situ, then called again.

    .venv/bin/python benchmarks/cache_penalty.py [--steps 3000]

The plant and the companion are stepped alternately on an in-memory link, as in
benchmarks/companion_cycle.py (FLY part, motors, NDOB). Every call of the compiled EKF
kernel (the plant's autopilot and the companion each make one per control step) is timed
as it happens, then made once more at once with the same arguments (the result of the
repeat is discarded): the first time pays for whatever the rest of the step evicted, the
repeat finds the kernel's code and data in cache. The ratio of the medians is the penalty
each part of a step pays in the loop.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from companion_cycle import CyclePair  # this folder (the script's, or put on sys.path)

from companion.estimation import ekf_jit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    args = ap.parse_args()
    pair = CyclePair("motors")
    kern = ekf_jit.kernel()
    situ: list[float] = []
    again: list[float] = []

    def timed(*kargs):  # noqa: ANN002, ANN202 - the kernel's own arguments
        t0 = time.perf_counter()
        out = kern(*kargs)
        t1 = time.perf_counter()
        kern(*kargs)  # the same inputs (the kernel does not modify them): caches warm now
        t2 = time.perf_counter()
        situ.append(t1 - t0)
        again.append(t2 - t1)
        return out

    original = ekf_jit.kernel
    try:
        pair.fly()
        ekf_jit.kernel = lambda: timed  # ekf_step looks the kernel up at each call
        for _ in range(args.steps):
            pair.plant_step()
            pair.comp.step(pair.now())
    finally:
        ekf_jit.kernel = original
        pair.close()
    s, r = np.median(situ) * 1e6, np.median(again) * 1e6
    print(f"EKF kernel, {len(situ)} calls (plant and companion): in the loop p50 {s:.1f} µs, "
          f"the same call again at once p50 {r:.1f} µs, ratio {s / r:.2f}")


if __name__ == "__main__":
    main()
