"""The environment that wrote a set of results: package versions, BLAS (threadpoolctl) and CPU.

``casadical reproduce`` writes it to ``environment.json`` beside the results
(not part of the reproducibility contract: :mod:`.check` skips it), so that a
difference found by ``--check`` can be traced to a CPU, a BLAS kernel or a
package version. ``requirements/reproduce.txt`` pins the versions that wrote
the committed ``results/``.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from importlib import metadata

__all__ = ["PACKAGES", "environment", "environment_json", "cpu_model"]

#: the packages whose versions can change results
PACKAGES = ("casadi", "numpy", "scipy", "cvxpy", "clarabel", "pandas", "threadpoolctl")


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux, else :func:`platform.processor`)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _numpy_simd() -> dict:
    try:
        from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__
    except ImportError:  # numpy < 2
        return {}
    return {
        "baseline": list(__cpu_baseline__),
        "dispatch_enabled": [d for d in __cpu_dispatch__ if __cpu_features__.get(d)],
    }


def environment() -> dict:
    """Versions, BLAS libraries (threadpoolctl: library, version, kernel architecture) and CPU, as a dict."""
    import numpy  # noqa: F401  (loads numpy's BLAS)
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS)
    from threadpoolctl import threadpool_info

    versions: dict[str, str | None] = {}
    for p in PACKAGES:
        try:
            versions[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            versions[p] = None
    blas = sorted(
        (
            {k: i.get(k) for k in ("internal_api", "prefix", "version", "architecture", "num_threads")}
            for i in threadpool_info()
            if i.get("user_api") == "blas"
        ),
        key=lambda b: (str(b["prefix"]), str(b["version"])),
    )  # load order varies
    env = {
        k: os.environ[k]
        for k in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "OMP_NUM_THREADS")
        if k in os.environ
    }
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "packages": versions,
        "blas": blas,
        "numpy_simd": _numpy_simd(),
        "environment_variables": env,
    }


def environment_json() -> str:
    """:func:`environment` as indented JSON (one trailing newline)."""
    return json.dumps(environment(), indent=2) + "\n"


if __name__ == "__main__":  # pragma: no cover
    sys.stdout.write(environment_json())
