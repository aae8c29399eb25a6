#!/usr/bin/env python
"""N = 4R + 2P + 3 (sec. 2.3.2) on every problem file and on generic chains: results/parameter_count.csv.

Runs the ``parameter_count`` study of :mod:`casadical.studies.reproduce` alone and writes
its tables into results/ (or --out DIR) — the same files, byte for byte, as
``casadical reproduce`` writes (which also puts the study's claim into
claims.csv and REPORT.md). ``--quick`` runs the reduced configuration.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from casadical.studies.reproduce import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main(study="parameter_count"))
