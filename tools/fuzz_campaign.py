"""Run the receive-path fuzz tests and print the tallies as markdown (docs/reliability.md).

    .venv/bin/python tools/fuzz_campaign.py            # the default (fast) run
    .venv/bin/python tools/fuzz_campaign.py --slow     # plus the long @slow campaign
    .venv/bin/python tools/fuzz_campaign.py --slow tests/test_signing.py   # one file

The tests are derandomized (fixed seeds), so the figures repeat from run to run."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FILES = ("tests/test_fuzz_plant.py", "tests/test_fuzz_links.py", "tests/test_signing.py")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--slow", action="store_true", help="include the @slow campaign")
    p.add_argument("files", nargs="*", default=list(FILES), help="test files (default: all)")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT / "tests"))
    import fuzzutil  # the same module object the tests fill (pytest puts tests/ first too)

    t0 = time.perf_counter()
    marker = "slow or not slow" if args.slow else "not slow"
    rc = pytest.main(["-q", "-p", "no:cacheprovider", "-m", marker,
                      *(str(ROOT / f) for f in args.files)])
    wall = time.perf_counter() - t0
    t = fuzzutil.TALLY
    print("\n| receive path | inputs tried | crashes | invalid commands executed |"
          "\n|---|---:|---:|---:|")
    for path in sorted(t.inputs):
        print(f"| {path} | {t.inputs[path]} | {t.crashes[path]} | {t.invalid_executed[path]} |")
    print(f"\npytest exit {int(rc)}, {wall:.1f} s wall ({marker})\n\noutcomes:")
    for k, n in sorted(t.outcomes.items()):
        print(f"  {k}: {n}")
    return int(rc)


if __name__ == "__main__":
    sys.exit(main())
