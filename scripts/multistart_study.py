#!/usr/bin/env python
"""Multi-start study of the calibration cost's minima (sec. 3.3): results/multistart_study.csv, multistart_minima.csv.

Runs the ``multistart`` study of :mod:`casadical.studies.reproduce` alone and writes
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
    raise SystemExit(main(study="multistart"))
