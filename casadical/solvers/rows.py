"""Weighted measurement rows: positions and orientations in one least-squares problem.

For M poses the residual is the stack

    e(r, t) = [ W_p (y − R_B(r) t − c_B(r)) ]      3M position rows (1/σ_pos, per axis)
              [ W_r φ(r)                    ]      3M orientation rows, φ = log(R_predᵀ R_meas)

with W = diag(1/σ) and the cost Σ(e/σ)² / 2. The orientation rows depend on
r only, so the problem stays separable: they are rows of the separable
system whose t-coefficients are zero. ``t(r)`` is the weighted least-squares
solution of the position rows, the projection P⊥ acts on the position rows
only, and the orientation rows join the projected residual and J_p as they
are. Written as "prediction" rows, the orientation block has A = 0 and
c = −W_r φ(r), so the solvers' formulas (ρ = y − A t − c, J_p = P⊥ ∂(A t + c)/∂r)
hold unchanged for the whole stack once the orthonormal factor of A is padded
with zero rows.

Without weights, robust weights or orientation rows every function here
returns exactly what the position-only code returns (bit-identical results).
Robust (IRLS) weights multiply a pose's rows by √w_i.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..analysis import (
    conditioning_rows,  # noqa: F401 - alias
    mad_sigma,  # noqa: F401 - alias
)
from ..fit_quality import (  # noqa: F401 - aliases
    CHI2_DOF_WARN,
    FIT_RMS_FRACTION,
    GROSS_FACTOR,
    LEVERAGE_POSES,
    LINK_CHANGE_FRACTION,
    fit_statistics,
    plausibility,
)

# the measurement model, its observation objects and the stacked rows live in casadical.observations
from ..observations import ORIENTATION_MODES, Rows, build_rows, decide_orientation  # noqa: F401
from ..observations.rows import (  # noqa: F401 - aliases
    DEFAULT_ANALYSIS_SIGMA,
    SIGMA_FLOOR,
    StackedKinematics,
    block_residuals,
    residual_jacobian,
    rows_active,
    separable,
    stacked_drc,
    weighted_residual,
    with_rows,
)
from ..uncertainty import uncertainty_rows  # noqa: F401 - alias

_SIGMA_FLOOR = SIGMA_FLOOR

__all__ = [
    "ORIENTATION_MODES",
    "Rows",
    "decide_orientation",
    "build_rows",
    "rows_active",
    "separable",
    "stacked_drc",
    "residual_jacobian",
    "weighted_residual",
    "block_residuals",
    "mad_sigma",
    "gram_fallback_note",
    "StackedKinematics",
    "DEFAULT_ANALYSIS_SIGMA",
    "estimate_joint_sigmas",
    "fit_statistics",
    "uncertainty_rows",
    "conditioning_rows",
]


def gram_fallback_note(prep) -> str | None:
    """A note if a gram backend was asked for but the rows need the dense path.

    Plain position rows and position rows with one weight per pose (isotropic σ,
    robust factors: :func:`.streaming_weighted.pose_weights`) run on the gram kernels.
    """
    if not rows_active(prep):
        return None
    if getattr(prep, "setups", None):  # the kernels know the main rows only (gram_supported)
        return "the gram backend does not take measurement setups yet; solved with the dense backend"
    from .streaming_weighted import pose_weights

    if pose_weights(prep) is not None:
        return None
    return "the gram backend does not take orientation rows or per-axis σ yet; solved with the dense backend"


# ---------------------------------------------------------------------------
# the separable pieces of the weighted stack

# ---------------------------------------------------------------------------
# σ estimation and fit statistics


def estimate_joint_sigmas(prep, solve_fn, robust: bool = False, rounds: int = 2) -> None:
    """Joint rows without σ: estimate σ_pos and σ_rot from the residuals of joint fits.

    Starts from 1 mm ≙ 1 mrad and re-estimates twice (variance components:
    σ̂²_k = ‖e_k‖²/(m_k (1 − n/m)) per block k, or 1.4826·MAD for a robust
    loss). Sets ``prep.rows.sp``/``sr`` in place, so every method solved on
    this ``prep`` uses the same weights.
    """
    rows, M = prep.rows, prep.M
    sp, sr = DEFAULT_ANALYSIS_SIGMA
    for _ in range(rounds):
        trial = replace(rows, sp=np.full((M, 3), sp), sr=np.full((M, 3), sr))
        res = solve_fn(with_rows(prep, trial))
        eta = res.eta[prep.free]
        ep = prep.y - prep.kin.positions(eta, prep.Q).ravel()
        from ..rotations import so3_log

        er = so3_log(prep.kin.fk_batch(eta, prep.Q)[:, :3, :3], rows.Rm).ravel()
        if robust:
            sp, sr = mad_sigma(ep), mad_sigma(er)
        else:
            f = max(1.0 - prep.free.sum() / float(with_rows(prep, trial).n_rows), 1e-3)
            sp, sr = float(np.sqrt(np.mean(ep**2) / f)), float(np.sqrt(np.mean(er**2) / f))
        sp, sr = max(sp, _SIGMA_FLOOR[0]), max(sr, _SIGMA_FLOOR[1])
    rows.sp, rows.sr = np.full((M, 3), sp), np.full((M, 3), sr)
    rows.sigma_note = (
        f"σ not given: estimated from the residuals of the joint fit, σ_pos {sp:.3g} mm, "
        f"σ_rot {np.degrees(sr):.3g}° ({'1.4826·MAD' if robust else 'variance components'}); "
        "give --sigma-pos/--sigma-rot to fix them"
    )
    prep.messages.append(rows.sigma_note)
