"""Monte Carlo comparison of the calibration solvers: convergence basin and speed.

Writes results/solver_comparison.csv, convergence_basin.png, convergence_basin_arms.png,
solver_times.png and solver_comparison.md (the same as ``casadical compare``)::

    python scripts/compare_solvers.py            # full study (~10-15 min on 2 cores)
    python scripts/compare_solvers.py --quick    # CI-sized, < 1 min, into results/quick/
    python scripts/compare_solvers.py --only-seed 123456789   # repeat one start alone

See casadical/studies/compare.py for the design and the global-optimum rule.
"""

from __future__ import annotations

import os
import sys

# single-threaded BLAS: the solvers' matrices are small and the runs are spread over the cores
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from casadical.cli.compare import main  # noqa: E402

if __name__ == "__main__":
    if "--check" in sys.argv[1:]:  # regenerate into a temporary folder and compare with results/ (check.py)
        from casadical.studies.check import check_script

        sys.exit(check_script(__file__, sys.argv[1:]))
    sys.exit(main())
