"""Where does the filters' remaining over-confidence come from? NEES by error kind.

    python tools/nees_diagnostics.py [--runs 100] [--steps 600] [--seed 5] [--modes ...]
    python tools/nees_diagnostics.py --variants [--scenario 3dc] [--level extreme] [--runs 100] [--steps 600]

The study itself (its flights, filters and variants, which the tests check) is
gcs/study/nees_diagnostics.py; this is its command line.
"""
from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs.study.nees_diagnostics import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
