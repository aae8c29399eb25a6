#!/usr/bin/env python3
"""Choose the code paths of "another CPU" for CI's second run, and confirm that they ran.

`python3 .ci/cpu_variant.py`           prints `export VAR=value` lines: an OpenBLAS kernel one step below the
                                       detected one (OPENBLAS_CORETYPE) and numpy's SIMD dispatch reduced to
                                       its baseline (NPY_DISABLE_CPU_FEATURES = the dispatch targets enabled here).
`python3 .ci/cpu_variant.py --confirm` (run under those variables) prints the kernel threadpoolctl reports and
                                       numpy's enabled dispatch targets; exits 1 if the variant did not take effect.

If the environment already sets OPENBLAS_CORETYPE (a CPU that needs it), it is kept and only the SIMD level is
reduced. The library forces one BLAS thread, so no thread-count variant.
"""

import os
import sys

#: OpenBLAS kernel (as threadpoolctl names it) → the kernel one step below on x86-64
LOWER = {
    "sapphirerapids": "Haswell",
    "cooperlake": "Haswell",
    "skylakex": "Haswell",
    "zen": "Haswell",
    "haswell": "Sandybridge",
    "sandybridge": "Nehalem",
    "excavator": "Nehalem",
    "steamroller": "Nehalem",
    "piledriver": "Nehalem",
    "bulldozer": "Nehalem",
    "nehalem": "Core2",
    "barcelona": "Core2",
}


def _blas():
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info

    return [
        (i.get("prefix"), i.get("version"), i.get("architecture"))
        for i in threadpool_info()
        if i.get("user_api") == "blas"
    ]


def _simd():
    from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__

    return list(__cpu_baseline__), [d for d in __cpu_dispatch__ if __cpu_features__.get(d)]


def choose() -> int:
    blas = _blas()
    arch = next((a for _, _, a in blas if a), None)
    out = []
    if os.environ.get("OPENBLAS_CORETYPE"):
        print(
            f"# OPENBLAS_CORETYPE={os.environ['OPENBLAS_CORETYPE']} is already set by the environment (this CPU "
            "needs it): kept; the second run differs by its SIMD level only",
            file=sys.stderr,
        )
    elif arch and arch.lower() in LOWER:
        out.append(f"export OPENBLAS_CORETYPE={LOWER[arch.lower()]}")
        print(f"# detected OpenBLAS kernel {arch}; second run: {LOWER[arch.lower()]}", file=sys.stderr)
    else:
        print(f"# detected OpenBLAS kernel {arch!r}: no lower kernel known; the BLAS kernel is kept", file=sys.stderr)
    base, enabled = _simd()
    if enabled:
        out.append(f"export NPY_DISABLE_CPU_FEATURES={','.join(enabled)}")
        print(f"# numpy SIMD: baseline {' '.join(base)}, dispatch {' '.join(enabled)} → disabled", file=sys.stderr)
    print("\n".join(out))
    return 0


def confirm() -> int:
    blas = _blas()
    base, enabled = _simd()
    want = os.environ.get("OPENBLAS_CORETYPE")
    off = [f for f in os.environ.get("NPY_DISABLE_CPU_FEATURES", "").split(",") if f]
    print(
        "second CPU variant: OpenBLAS "
        + "; ".join(f"{p} {v}: kernel {a}" for p, v, a in blas)
        + f" | numpy SIMD baseline {' '.join(base)}, dispatch enabled: {' '.join(enabled) or 'none'}"
    )
    bad = [a for _, _, a in blas if want and (a or "").lower() != want.lower()]
    bad += [f for f in off if f in enabled]
    if bad:
        print(f"the variant did not take effect: {bad}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(confirm() if "--confirm" in sys.argv[1:] else choose())
