"""The Gram backend's old home: aliases of :mod:`casadical.evaluators.gram` and the Gram entry points.

The kernels, passes, ``gram_at`` and ``gram_conditioning`` live in
:mod:`casadical.evaluators.gram`; the two-step and variable-projection loops
in :mod:`.two_step` and :mod:`.varpro` run on either evaluator.
:func:`two_step_gram` and :func:`varpro_gram` are those loops with the Gram
evaluator forced.
"""

from __future__ import annotations

from ..evaluators.gram import (  # noqa: F401 (the old names: tests, scripts/benchmark.py)
    FUSED_CAPACITIES,
    MID,
    SMALL,
    GramKernels,
    _FusedCall,
    _kernel_key,
    gram_at,
    gram_conditioning,
    joint_features,
    kernels_for,
)
from .common import Options, Prepared

__all__ = ["GramKernels", "gram_at", "gram_conditioning", "kernels_for", "two_step_gram", "varpro_gram"]


def two_step_gram(
    prep: Prepared,
    opts: Options,
    chunk: int = 4096,
    workers: int | None = None,
    warm_start: int | None = 20000,
    fallback: bool = True,
):
    """The two-step method on the Gram evaluator (:func:`.two_step.solve_two_step` with ``backend='gram'``,
    without the check for rows that need the dense backend)."""
    from .two_step import _two_step

    return _two_step(prep, opts, True, chunk, workers, warm_start, fallback)


def varpro_gram(
    prep: Prepared,
    opts: Options,
    jacobian: str = "golub-pereyra",
    chunk: int = 4096,
    workers: int | None = None,
    lam0: float = 1e-3,
    warm_start: int | None = 20000,
    statistical: bool = False,
):
    """Variable projection with Levenberg–Marquardt damping on the Gram evaluator (:func:`.varpro.solve_varpro`
    with ``backend='gram'``, without the check for rows that need the dense backend)."""
    from .varpro import _varpro

    return _varpro(prep, opts, jacobian, "lm", lam0, True, chunk, workers, warm_start, statistical)
