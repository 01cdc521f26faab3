#!/usr/bin/env python3
"""NOTES.md's time-scale-separation check: the position/attitude observers fed the commanded
u, τ (NDOB_OBS_FEED = 0, the paper's reading) or the realised ones (= 1), at rising observer
gains, on a scenario. Prints max/RMS position error per case (docs/results.md).

    .venv/bin/python tools/observer_feed.py --scenario paper
"""

from __future__ import annotations

import argparse
import dataclasses

from sitl_plant.runner import run_inproc
from sitl_plant.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--kp", default="20,40,80", help="comma-separated position observer gains")
    args = ap.parse_args()
    base = load_scenario(args.scenario)
    print(f"{'K_p':>6} {'feed':>13} {'max e_p m':>10} {'rms e_p m':>10} {'max e_att':>10}")
    for kp in (float(k) for k in args.kp.split(",")):
        for feed, label in ((0, "commanded"), (1, "realised"), (2, "u cmd/τ real")):
            g = dataclasses.replace(base.ndob, kp=kp, obs_feed=feed)
            m = run_inproc(dataclasses.replace(base, ndob=g), "ndob").metrics
            print(f"{kp:>6g} {label:>13} {m.max_pos_error_m:>10.4f} {m.rms_pos_error_m:>10.4f} "
                  f"{m.max_att_error_rad:>10.4f}", flush=True)


if __name__ == "__main__":
    main()
