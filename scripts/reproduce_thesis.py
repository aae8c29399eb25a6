#!/usr/bin/env python
"""Reproduce the results section (sec. 5) of Ives (1995) into results/ (or --out DIR).

Thin wrapper around :func:`casadical.studies.reproduce.reproduce`; the same as
``casadical reproduce [--out DIR] [--quick]``.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from casadical.studies.reproduce import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
