"""Can the fit be trusted? χ² and dof, outlier flags, nearly unidentifiable directions and the scale checks.

:func:`fit_statistics` runs after every solve (``solvers.solve_prepared``): the χ² of the weighted rows at
the solution, the outlier flags of :func:`casadical.analysis.flag_outliers` (with per-pose leverages), the
fit-quality warnings (gross errors, χ²/dof too large with σ given) and the plausibility checks of
:func:`plausibility` (can the data belong to this model?). A converged fit that fails them is not a success
the user should trust; the warnings say why and what to do.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from .analysis import OUTLIER_THRESHOLD, flag_outliers, pose_leverage
from .conditioning import positive_definite
from .evaluators import hat as _hat
from .evaluators.gram import FUSED_CAPACITIES, positions_jacobian, studentized_residuals
from .evaluators.linalg import all_finite
from .identifiability import NEAR_RTOL, NULL_RTOL, near_message, nearly_unidentifiable
from .limits import DENSE_POSES
from .observations import PositionObservation, Rows
from .observations.rows import weighted_residual, with_rows
from .problem import _kinematics, length_scale
from .rotations import so3_log

__all__ = [
    "fit_statistics",
    "plausibility",
    "LEVERAGE_POSES",
    "GROSS_FACTOR",
    "CHI2_DOF_WARN",
    "FIT_RMS_FRACTION",
    "LINK_CHANGE_FRACTION",
]


def fit_statistics(prep, res) -> dict:
    """χ² of the weighted rows at the solution, dof, χ²/dof (σ given) and outlier flags per pose."""

    rows = prep.rows if prep.rows is not None else Rows()
    orientation = prep.orientation if prep.orientation is not None else "none"
    out: dict = {"orientation": orientation, "sigma_note": rows.sigma_note}
    if not all_finite(res.eta):
        return out
    if prep.M == 0:  # setup rows only (sockets, planes): χ² of the stacked rows, no per-pose position checks
        e = prep.residual(res.eta[prep.free])
        dof = int(e.size - prep.free.sum())
        chi = {"chi2": float(e @ e), "dof": dof, "chi2_per_dof": float(e @ e) / dof if dof > 0 else float("nan")}
        return {**out, **chi, "outliers": np.zeros(0, bool), "n_outliers": 0, "fit_warnings": [], "near_directions": []}
    # (prep.caches, not the prep.extra view: each of its look-ups builds the view, ~1 µs)
    hit = prep.caches.get("kin_full")  # the full model's Kinematics: hashing the model costs ~10 µs a time
    kin = hit[1] if hit is not None and hit[0] is prep.model else _kinematics(prep.model)
    prep.caches["kin_full"] = (prep.model, kin)
    # unit-weight position rows: e is ep, one evaluation (setups bring rows of their own: the stacked e)
    plain = rows.Rm is None and rows.sp is None and not prep.setups
    jac = _FreeJacobian(prep, res)  # one evaluation for the leverages and the near directions
    if rows.Rm is not None:
        T = kin.fk_batch(res.eta, prep.Q)
        ep = prep.P - T[:, :3, 3]
        er = so3_log(T[:, :3, :3], rows.Rm)
    else:  # positions only: compiled chunks for many poses (fk_batch's map(M) takes ~30 s at 10⁶)
        pos = jac.positions() if not prep.setups else None  # few poses: with J, in one compiled call
        ep = prep.P - (pos if pos is not None else _positions(kin, res.eta, prep.Q))
        if prep.M >= REUSE_POSES and not prep.setups:  # the residual table's, unless it is not the same set
            out["_position_errors"] = ep
        er = None
    e = ep.ravel() if plain else weighted_residual(with_rows(prep, replace(rows, robust=None)), res.eta[prep.free])
    dof = int(e.size - _n_free(prep))
    chi2 = float(e @ e)
    out.update(chi2=chi2, dof=dof, chi2_per_dof=chi2 / dof if (rows.sigma_given and dof > 0) else float("nan"))
    given = rows.sigma_given or rows.sp is not None
    lev, factor, r = _leverage(prep, res, rows, given, e.size, dof, jac, ep)
    flags, info = flag_outliers(
        ep, er, rows.sp if given else None, rows.sr if given else None, leverage=lev, factor=factor, studentized=r
    )
    out.update(
        outliers=flags, n_outliers=int(flags.sum()), outlier_sigma={k: v for k, v in info.items() if k != "ratio"}
    )
    out.update(plausibility(prep, res, kin, ep))
    near = _near_directions(prep, res, jac)
    out["near_directions"] = [d.text for d in near]
    if near:
        out["fit_warnings"].append(near_message(near))
    out["fit_warnings"] = _residual_warnings(prep, res, ep, flags, info, out) + out["fit_warnings"]
    return out


#: from this many poses on, the calibration set's position residuals (measured − predicted, mm) go to the
#: result as ``extra['_position_errors']`` for :func:`casadical.analysis.residuals` (10⁶ poses: 0.2 s)
REUSE_POSES = 10_000

#: above this many poses the outlier test scales residuals by √(rows/dof) instead of per-pose leverages
LEVERAGE_POSES = DENSE_POSES


class _FreeJacobian:
    """The free parameters' position J at the solution for a subset of poses, evaluated once per subset."""

    def __init__(self, prep, res) -> None:
        self.prep, self.eta = prep, res.eta[prep.free][: _n_params(prep)]
        self.hit: tuple[np.ndarray | None, np.ndarray] | None = None
        self._reset()

    def _reset(self) -> None:  # a new J: nothing derived from the last one holds
        self.svd: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None
        self.sc: tuple[np.ndarray, np.ndarray] | None = None
        self.proved = False  # well conditioned, proved by the compiled studentization (:meth:`studentized`)

    def __call__(self, idx: np.ndarray | None) -> np.ndarray:
        """J (3·len(idx) × n_free) of the poses ``idx`` (None: all)."""
        M = self.prep.M
        if idx is not None and len(idx) == M and (M == 0 or (idx[0] == 0 and idx[-1] == M - 1)):
            idx = None  # a sorted subset of all M poses is all of them
        if self.hit is not None and (
            self.hit[0] is idx or (idx is not None and self.hit[0] is not None and np.array_equal(self.hit[0], idx))
        ):
            return self.hit[1]
        Q = self.prep.Q if idx is None else self.prep.Q[idx]
        J = self.prep.kin.jacobian_batch(self.eta, Q)[1]  # (a buffer call for a few poses)
        self.hit = (idx, J)
        self._reset()
        return J

    def positions(self) -> np.ndarray | None:
        """Tool positions (M, 3) at the solution with J of all poses in one compiled call (≤ 64 poses and
        the Gram kernels built: :func:`casadical.evaluators.gram.positions_jacobian`), else None."""
        if self.prep.M > FUSED_CAPACITIES[-1]:
            return None
        got = positions_jacobian(self.prep, self.eta)
        if got is None:
            return None
        self.hit = (None, got[1])
        self._reset()
        return got[0]

    def scaled_svd(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(column norms d, U, s) of the last J with its columns normalised, computed once.

        U is an orthonormal basis of J's range (the hat matrix is U Uᵀ) and s its singular values,
        descending, or None for a J proved well conditioned (:func:`_range_basis`: every relative σ
        above :data:`GRAM_RTOL`, so of full rank and without a nearly unidentifiable direction).
        """
        if self.svd is None:
            d, A = self.scaled()
            self.svd = (d, *_range_basis(A))
        return self.svd

    def scaled(self) -> tuple[np.ndarray, np.ndarray]:
        """(column norms d, J with its columns normalised) of the last J, computed once."""
        if self.sc is None:
            J = self.hit[1] if self.hit is not None else self(None)
            d = np.sqrt((J * J).sum(axis=0))  # np.linalg.norm(J, axis=0), without its wrapper
            self.sc = (d, J / np.where(d > 0, d, 1.0))
        return self.sc

    def singular_values(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(d, s) of :meth:`scaled_svd` without U where :meth:`studentized` proved J well conditioned (s None)."""
        if self.proved:
            return self.scaled()[0], None
        d, _, s = self.scaled_svd()
        return d, s

    def studentized(self, ep: np.ndarray) -> np.ndarray | None:
        """The studentized residuals of all poses and the proof of good conditioning in one compiled call
        (:func:`casadical.evaluators.gram.studentized_residuals`: no QR in numpy), or None."""
        if self.hit is None or self.hit[0] is not None:
            self(None)
        r = studentized_residuals(self.prep, self.scaled()[1], ep)
        self.proved = r is not None
        return r


#: relative singular value of the column-normalised J above which it counts as well conditioned (proved by a
#: shifted Cholesky factorisation, :func:`_range_basis` or the compiled studentization): 10× the near-direction
#: test's NEAR_RTOL (one definition, in the kernel that proves it too)
GRAM_RTOL = _hat.GRAM_RTOL


def _range_basis(A: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(U, s): an orthonormal basis of A's range and A's singular values, descending (A tall, full rank or not);
    s None where A is proved well conditioned: every σ/σmax above :data:`GRAM_RTOL`.

    The proof: a Cholesky factorisation of AᵀA − GRAM_RTOL²·trace(AᵀA)·I (so λmin > GRAM_RTOL²·λmax; its
    rounding, ~n·ε·λmax, is far below the shift); then U is Q of A's QR (the hat matrix Q Qᵀ = U Uᵀ of the
    SVD), 30 against 65 µs for the PUMA's 72 × 27 J. Else the SVD. (numpy's LAPACK: a two-step solve does
    not import scipy, 0.3 s of a process's first solve.)
    """
    m, n = A.shape
    if 0 < n <= m:
        G = A.T @ A
        G.flat[:: n + 1] -= GRAM_RTOL**2 * float(G.trace())
        if positive_definite(G):
            if _QR is not None:  # numpy's own gufuncs: the same LAPACK calls, without their wrappers
                qr_raw, qr_q = _QR
                a = np.array(A, dtype=float)  # factorised in place
                return qr_q(a, qr_raw(a, signature="d->d"), signature="dd->d"), None
            return np.linalg.qr(A)[0], None
    U, sv, _ = np.linalg.svd(A, full_matrices=False)
    return U, sv


def _numpy_qr():
    """(Householder QR, its Q) as numpy's private gufuncs, which ``np.linalg.qr`` calls inside ~7 µs of
    argument checks, copies and ``triu`` (the PUMA's 72 × 27 QR: 16 against 23 µs; the same bits,
    tests/test_fit_quality_fast.py); None where numpy lacks them."""
    try:
        from numpy.linalg import _umath_linalg as ul

        return ul.qr_r_raw, ul.qr_reduced
    except (ImportError, AttributeError):
        return None


_QR = _numpy_qr()


def _n_free(prep) -> int:
    """The number of free entries of η (``prep.free.sum()``), once per problem."""
    hit = prep.caches.get("n_free")
    if hit is not None and hit[0] is prep.free:
        return hit[1]
    n = int(prep.free.sum())
    prep.caches["n_free"] = (prep.free, n)
    return n


def _n_params(prep) -> int:
    """The free model's parameter count, once per problem (the model's property rebuilds a list)."""
    hit = prep.caches.get("n_free_params")
    if hit is not None and hit[0] is prep.free_model:
        return hit[1]
    n = prep.free_model.n_params
    prep.caches["n_free_params"] = (prep.free_model, n)
    return n


def _leverage(
    prep,
    res,
    rows: Rows,
    given: bool,
    n_rows: int,
    dof: int,
    jac: _FreeJacobian | None = None,
    ep: np.ndarray | None = None,
):
    """(H_ii blocks or None, factor, studentized position residuals or None) for
    :func:`.analysis.flag_outliers` at the solution.

    The position rows' hat matrix, of the σ- and robust-weighted J the fit
    used; with orientation rows, or many poses, None and √(rows/dof). For
    unweighted rows of a J proved well conditioned, with ``ep`` given and
    the kernel compiled, the studentized residuals themselves in one
    compiled call (:func:`.evaluators.gram.studentized_residuals`) and no
    H_ii blocks.
    """
    factor = float(np.sqrt(n_rows / dof)) if dof > 0 else 1.0
    if rows.Rm is not None or prep.M > LEVERAGE_POSES or _n_params(prep) == 0 or dof <= 0 or prep.setups:
        return None, factor, None
    try:
        J = np.asarray((jac or _FreeJacobian(prep, res))(None), float)
    except Exception:  # noqa: BLE001 - a diagnosis, never a reason to lose the fit
        return None, factor, None
    k = PositionObservation.rows_per_pose()  # the position rows of each pose
    w = res.extra.get("robust", {}).get("weights")
    if not np.all(np.isfinite(J)):
        return None, factor, None
    if jac is not None and not (given and rows.sp is not None) and w is None:
        # unweighted rows: the hat matrix is that of the column-normalised J (invariant to column scaling),
        # whose SVD the near-direction test needs too
        if ep is not None:  # proved well conditioned and r in one compiled call, if built
            r = jac.studentized(ep)
            if r is not None:
                return None, 1.0, r
        _, U, sv = jac.scaled_svd()
        return pose_leverage(J, prep.M, (U, np.ones(U.shape[1]) if sv is None else sv)), 1.0, None
    if given and rows.sp is not None:
        J = J / np.broadcast_to(rows.sp, (prep.M, k)).reshape(-1, 1)
    if w is not None:
        J = J * np.repeat(np.sqrt(np.asarray(w, float)), k)[:, None]
    return pose_leverage(J, prep.M), 1.0, None


def _near_directions(prep, res, jac: _FreeJacobian | None = None) -> list:
    """Nearly unidentifiable directions of the free parameters' position J at the solution (≤ 2000 poses)."""
    if _n_params(prep) < 2:
        return []
    idx = prep.rank_index
    try:
        if prep.setups:  # the stacked rows: a setup's rows see parameters the main rows do not (other tools)
            J = np.asarray(prep.jacobian(res.eta[prep.free][: prep.free_model.n_params])[1], float)
        else:
            J = (jac or _FreeJacobian(prep, res))(None if idx is None else idx[idx < prep.M])
    except Exception:  # noqa: BLE001 - a diagnosis, never a reason to lose the fit
        return []
    if jac is not None and jac.hit is not None and jac.hit[1] is J:
        d, s = jac.singular_values()
    else:
        d = np.linalg.norm(J, axis=0)
        s = np.linalg.svd(J / np.where(d > 0, d, 1.0), compute_uv=False)
    if not np.all(d > 0):
        return []
    # the common case: no naming (s None: proved above GRAM_RTOL > NEAR_RTOL; else one SVD of the small J)
    if s is None or s.size == 0 or s[-1] > NEAR_RTOL * s[0]:
        return []
    return nearly_unidentifiable(J, prep.free_model.names, NEAR_RTOL, NULL_RTOL)


#: a pose whose ‖e‖/σ̂ exceeds this many times the outlier threshold is a gross error (χ²₃ ≈ 65: p ≈ 1e-13)
GROSS_FACTOR = 2.0


#: χ²/dof above this with σ given: σ is too small for these residuals
CHI2_DOF_WARN = 2.0


def _residual_warnings(prep, res, ep: np.ndarray, flags: np.ndarray, info: dict, stats: dict) -> list[str]:
    """Gross errors under the linear loss, and χ²/dof > 2 with σ given."""
    out = []
    robust = res.extra.get("robust") or res.options.get("loss", "linear") != "linear"
    ratio = info.get("ratio")
    if ratio is None:
        ratio = np.linalg.norm(ep, axis=1) / max(info.get("sigma_pos_mm", np.nan), 1e-300)
    gross = np.flatnonzero(ratio > GROSS_FACTOR * OUTLIER_THRESHOLD)
    if gross.size and not robust and gross.size < prep.M / 2:
        labels = prep.pose_labels
        names = [str(labels[i]) if labels is not None and len(labels) == prep.M else str(i + 1) for i in gross]
        shown = ", ".join(names[:10]) + (f" and {len(names) - 10} more" if len(names) > 10 else "")
        out.append(
            f"pose(s) {shown}: studentized residual up to {float(ratio[gross].max()):.3g} σ̂ (σ̂ = "
            f"{info['sigma_pos_mm']:.3g} mm), far beyond the rest (> {GROSS_FACTOR * OUTLIER_THRESHOLD:.3g} σ̂): "
            "a gross error (a wrong joint value, a mis-seated target) pulls the whole least-squares fit; "
            "refit with --loss huber --reject-outliers (API: loss='huber', reject_outliers=True)"
        )
    c = stats.get("chi2_per_dof", float("nan"))
    if np.isfinite(c) and c > CHI2_DOF_WARN:
        out.append(
            f"χ²/dof = {c:.3g} > {CHI2_DOF_WARN:g} with σ given: the residuals are larger than σ says "
            "(σ too small, or an effect the model lacks); outlier flags and standard errors that use σ "
            "are then too many and too small"
        )
    return out


#: a calibrated robot leaves an RMS position error below this fraction of the workspace scale (0.05 % for
#: the thesis PUMA, 0.01 % for the GMF): more means the data cannot be this robot's
FIT_RMS_FRACTION = 0.01


#: a calibration corrects link geometry by millimetres: a translation (after the first joint) changed by more
#: than this fraction of the workspace scale is a different robot, not a correction (PUMA: 3.7 mm of 640)
LINK_CHANGE_FRACTION = 0.1


def plausibility(prep, res, kin, ep: np.ndarray) -> dict:
    """The fit's scale checks: can the data belong to this model?

    The workspace scale S is the larger of the data's RMS distance from the
    origin and the nominal model's at the same joint values (all-zero or
    collapsed positions cannot make it small). Returns ``cal_rms_mm``,
    ``nominal_rms_mm``, ``scale_mm``, ``max_link_change`` (name, mm) and
    ``fit_warnings`` (sentences) when the calibrated RMS error exceeds
    :data:`FIT_RMS_FRACTION`·S or a translation after the first joint
    moved by more than :data:`LINK_CHANGE_FRACTION`·S.
    """

    S, nominal_rms, link, names = _plausibility_constants(prep, kin)
    rms = math.sqrt(float((ep * ep).sum(axis=1).sum()) / ep.shape[0])  # np.mean(np.sum(ep**2, axis=1)): same bits
    change = np.abs(res.eta - res.eta0)
    cand = [(change[k], names[k]) for k in link]
    worst = max(cand) if cand else (0.0, "")
    out: dict[str, Any] = {
        "cal_rms_mm": rms,
        "nominal_rms_mm": nominal_rms,
        "scale_mm": S,
        "max_link_change": (worst[1], float(worst[0])),
        "fit_warnings": [],
    }
    why = (
        "the data may not belong to this model (another robot's data, joint values that do not match the "
        "positions, shifted rows, wrong units or a collapsed measurement), or the fit found a false minimum "
        "from a poor start"
    )
    if not rms <= FIT_RMS_FRACTION * S:
        out["fit_warnings"].append(
            f"calibration RMS error {rms:.3g} mm is {100 * rms / S:.2g} % of the workspace scale {S:.3g} mm "
            f"(nominal model: {nominal_rms:.3g} mm); a calibrated robot leaves < {100 * FIT_RMS_FRACTION:g} %: {why}"
        )
    if worst[0] > LINK_CHANGE_FRACTION * S:
        out["fit_warnings"].append(
            f"the fit moved {worst[1]} by {worst[0]:.3g} mm, {100 * worst[0] / S:.2g} % of the workspace scale "
            f"{S:.3g} mm; a calibration corrects link geometry by far less (< {100 * LINK_CHANGE_FRACTION:g} %): "
            f"{why}"
        )
    return out


def _plausibility_constants(prep, kin) -> tuple[float, float, list[int], list[str]]:
    """(workspace scale S, nominal RMS error, η positions of the link translations, names): once per problem."""
    hit = prep.caches.get("plausibility")
    if hit is not None and hit[0] is prep.model and hit[1] is prep.P:
        return hit[2]
    model = prep.model
    idx = prep.rank_index
    idx = np.arange(prep.M) if idx is None else idx[idx < prep.M]
    with np.errstate(all="ignore"):
        nom = _positions(kin, prep.eta0_full, np.ascontiguousarray(prep.Q[idx]))
    P = prep.P[idx]
    S = max(length_scale(P), length_scale(nom))
    nominal_rms = float(np.sqrt(np.mean(np.sum((P - nom) ** 2, axis=1))))
    first_joint = next((i for i, e in enumerate(model.elements) if e.is_active), len(model.elements))
    link_ids = {id(e) for e in model.elements[first_joint + 1 :] if e.kind == "T"}
    params = model.parameters
    out = (S, nominal_rms, [k for k, e in enumerate(params) if id(e) in link_ids], [e.name for e in params])
    prep.caches["plausibility"] = (prep.model, prep.P, out)
    return out


def _positions(kin, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Tool positions (M, 3), mm: :meth:`Kinematics.positions`, for a few poses through a
    ``Function.buffer()`` call (the DM conversions of ``Function.__call__`` cost ~50 µs, most of a
    small solve's fit statistics)."""
    M = Q.shape[0]
    if not 0 < M <= 256 or not Q.flags.c_contiguous:
        return kin.positions(eta, Q)
    from .compile import NativeFunction

    key = ("position_buffer", M)
    f = kin._maps.get(key)
    if f is None:  # eta is one input for all poses (not repeated M times)
        f = NativeFunction(kin.position.map(f"position_b{M}", "serial", M, [1], []))
        kin._maps[key] = f
    return f.raw(Q, np.asarray(eta, float))[0].reshape(M, 3).copy()  # a C-ordered (M, n) Q is n × M column-major
