#!/usr/bin/env python3
"""Print the ultimate bounds (docs/theory.md §4) for a scenario's NDOB gains.

    .venv/bin/python tools/bounds.py paper
"""

import sys

from companion.control.analysis import paper_bounds_table
from sitl_plant.scenario import load_scenario

if __name__ == "__main__":
    print(paper_bounds_table(load_scenario(sys.argv[1] if len(sys.argv) > 1 else "paper").ndob))
