"""Pose selection: D-optimal choice of K calibration poses from a candidate set.

With J_i the 3×N position Jacobian of candidate pose i (at the best
available parameters), the information matrix of a pose set S is
Σ_{i∈S} J_iᵀJ_i and a D-optimal set maximises its log-determinant, i.e.
minimises the volume of the parameter confidence ellipsoid
(det Cov ∝ 1/det of the information matrix). We solve

1. the convex relaxation: maximise log det Σ λ_i J_iᵀJ_i subject to
   Σ λ_i = K, 0 ≤ λ_i ≤ 1 (cvxpy; Clarabel, SCS fallback);
2. round: the K candidates of largest λ_i;
3. optionally polish by Fedorov-style exchange: swap a chosen and an unchosen
   pose while that increases log det (best swap first).

The relaxation's optimum bounds every K-pose design from above, so
``efficiency = exp((logdet − logdet_relaxation)/N)`` ≤ 1 measures how far
the chosen set can be from the best one (D-efficiency).

Column scaling does not change the D-optimal design (det(DAD) =
det(D)²·det(A)); the columns are normalised over the candidate set only to
make the conic problem numerically well posed. All log-determinants here
are of that column-normalised information matrix (dimensionless).

The Jacobians must be regular for some design: at the PUMA's nominal
parameters they are not (tool point on joint six's axis), so by default a
singular evaluation point is replaced by a random point near it (see
:func:`casadical.identifiability.random_near_nominal`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .conditioning import column_norm_scaling
from .model import RobotModel

if TYPE_CHECKING:  # pragma: no cover
    from .kinematics import Kinematics

__all__ = [
    "DesignResult",
    "pose_jacobians",
    "design_scaling",
    "information_logdet",
    "d_optimal_relaxation",
    "round_design",
    "exchange_polish",
    "design_poses",
]


@dataclass
class DesignResult:
    """A chosen pose set.

    Attributes
    ----------
    indices : ndarray of int (K,)
        Chosen candidate rows (0-based, ascending).
    K : int
    logdet : float
        log det of the (column-normalised) information matrix of the set.
    logdet_rounded : float
        Same before the exchange polish.
    logdet_relaxation : float
        Optimum of the relaxation (an upper bound for any K-pose set).
    efficiency : float
        exp((logdet − logdet_relaxation)/N) ∈ (0, 1].
    weights : ndarray (n_candidates,)
        λ of the relaxation.
    eta : ndarray
        Parameters at which the Jacobians were evaluated (internal units).
    at : str
        ``given`` or ``random`` (near the given eta).
    swaps : int
        Exchanges made by the polish.
    solver : str
    messages : list of str
    """

    indices: np.ndarray
    K: int
    logdet: float
    logdet_rounded: float
    logdet_relaxation: float
    efficiency: float
    weights: np.ndarray
    eta: np.ndarray
    at: str
    swaps: int = 0
    solver: str = ""
    messages: list[str] = field(default_factory=list)


#: solver tolerances of the relaxation (its λ only seed the rounding and the exchange)
_SOLVER_OPTS = {"CLARABEL": {"tol_gap_abs": 1e-6, "tol_gap_rel": 1e-6, "tol_feas": 1e-7}, "SCS": {"eps": 1e-5}}


def pose_jacobians(kin: Kinematics, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Per-pose Jacobians, shape (n_poses, rows, N): 3 position rows, or 6 with a
    :class:`~casadical.solvers.rows.StackedKinematics` (weighted position + orientation rows)."""
    _, J = kin.jacobian_batch(np.asarray(eta, float), Q)
    return J.reshape(np.atleast_2d(Q).shape[0], -1, J.shape[1])


def design_scaling(Js: np.ndarray, K: int) -> np.ndarray:
    """Column factors making Σ over all candidates of (J_i D)ᵀ(J_i D) have diagonal K (so K/n per pose)."""
    n, _, N = Js.shape
    return column_norm_scaling(Js.reshape(-1, N)) * math.sqrt(K)


def information_logdet(Js: np.ndarray, idx: np.ndarray, D: np.ndarray | None = None) -> float:
    """log det Σ_{i∈idx} (J_i D)ᵀ(J_i D) (−inf if singular)."""
    A = Js[np.asarray(idx, int)]
    if D is not None:
        A = A * D
    A = A.reshape(-1, Js.shape[2])
    sign, ld = np.linalg.slogdet(A.T @ A)
    return float(ld) if sign > 0 else float("-inf")


def d_optimal_relaxation(As: np.ndarray, K: int, solver: str | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Solve max log det Σ λ_i A_iᵀA_i, Σλ = K, 0 ≤ λ ≤ 1.

    Parameters
    ----------
    As : ndarray (n, 3, N)
        (Scaled) per-pose Jacobians.
    K : int
    solver : {'CLARABEL', 'SCS'}, optional

    Returns
    -------
    lam : ndarray (n,)
    info : dict with ``logdet``, ``solver``, ``status``.
    """
    import cvxpy as cp

    n, _, N = As.shape
    G = np.einsum("kri,krj->kij", As, As)  # n × N × N
    installed = set(cp.installed_solvers())
    order = [solver.upper()] if solver else [s for s in ("CLARABEL", "SCS") if s in installed]
    lam = cp.Variable(n)
    # X = Σ λ_i G_i imposed on the upper triangle: keeps the PSD cone on X alone
    # (about twice as fast with Clarabel as log_det of the affine expression)
    X = cp.Variable((N, N), symmetric=True)
    iu = np.triu_indices(N)
    Fu = G[:, iu[0], iu[1]]
    prob = cp.Problem(cp.Maximize(cp.log_det(X)), [X[iu] == Fu.T @ lam, cp.sum(lam) == K, lam >= 0, lam <= 1])
    errors = []
    for s in order:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                prob.solve(solver=s, **_SOLVER_OPTS.get(s, {}))
        except Exception as exc:  # try the next solver
            errors.append(f"{s}: {exc}")
            continue
        if lam.value is not None and prob.status in ("optimal", "optimal_inaccurate"):
            val = np.clip(np.asarray(lam.value, float).ravel(), 0.0, 1.0)
            return val, {"logdet": float(prob.value), "solver": s, "status": str(prob.status)}
        errors.append(f"{s}: status {prob.status}")
    raise RuntimeError("the D-optimal relaxation failed: " + "; ".join(errors))


def round_design(lam: np.ndarray, K: int) -> np.ndarray:
    """The K candidates of largest weight (ties broken by index), ascending."""
    order = np.lexsort((np.arange(lam.size), -np.asarray(lam)))
    return np.sort(order[:K])


def exchange_polish(
    As: np.ndarray, idx: np.ndarray, max_swaps: int = 500, tol: float = 1e-10
) -> tuple[np.ndarray, int]:
    """Fedorov-style exchange: best improving swap (chosen ↔ unchosen) until none improves log det.

    Returns
    -------
    (indices ascending, number of swaps)
    """
    n, _, N = As.shape
    G = np.einsum("kri,krj->kij", As, As)
    chosen = list(np.asarray(idx, int))
    Mtot = G[chosen].sum(axis=0)
    sign, cur = np.linalg.slogdet(Mtot)
    cur = cur if sign > 0 else -np.inf
    swaps = 0
    while swaps < max_swaps:
        in_set = np.zeros(n, bool)
        in_set[chosen] = True
        out = np.flatnonzero(~in_set)
        if out.size == 0:
            break
        best = (cur, None, None)
        for pos, i in enumerate(chosen):
            Mi = Mtot - G[i]
            sg, ld = np.linalg.slogdet(Mi[None, :, :] + G[out])
            ld = np.where(sg > 0, ld, -np.inf)
            j = int(np.argmax(ld))
            if ld[j] > best[0] + tol * max(1.0, abs(best[0]) if np.isfinite(best[0]) else 1.0):
                best = (float(ld[j]), pos, int(out[j]))
        if best[1] is None:
            break
        _, pos, j = best
        Mtot = Mtot - G[chosen[pos]] + G[j]
        chosen[pos] = j
        cur = best[0]
        swaps += 1
    return np.sort(np.array(chosen, int)), swaps


def _inside_limits(model, Q: np.ndarray, K: int) -> np.ndarray | None:
    """Indices of the candidates inside the model's joint limits, or None when all are (or no limits)."""
    lim = model.joint_limits
    if lim is None:
        return None
    inside = np.all((Q >= lim[:, 0]) & (Q <= lim[:, 1]), axis=1)
    if inside.all():
        return None
    keep = np.flatnonzero(inside)
    if keep.size < K:
        raise ValueError(
            f"only {keep.size} of the {len(Q)} candidate poses are inside the model's joint "
            f"limits, fewer than K = {K}; give candidates inside them (casadical info MODEL)"
        )
    return keep


def _check_design(kin, K: int, n: int, N: int, at: str) -> None:
    """Clear errors for a pose count the candidates or the parameters cannot take."""
    if K < 1:
        raise ValueError(f"K must be a positive number of poses, got {K}")
    if K > n:
        raise ValueError(f"K = {K} poses requested but the candidate set has only {n}")
    rp = int(getattr(kin, "rows_per_pose", 3))
    if rp * K < N:
        raise ValueError(
            f"K = {K} poses give {rp * K} equations for {N} parameters: choose K ≥ {math.ceil(N / rp)} ({rp}K ≥ N)"
        )
    if at not in ("given", "random"):
        raise ValueError(f"at must be 'given' or 'random', got {at!r}")


def design_poses(
    kin: Kinematics,
    model: RobotModel,
    Q: np.ndarray,
    K: int,
    eta: np.ndarray | None = None,
    at: str = "given",
    polish: bool = True,
    seed: int = 0,
    solver: str | None = None,
) -> DesignResult:
    """Choose K of the candidate poses Q by D-optimal design.

    Parameters
    ----------
    kin : Kinematics
    model : RobotModel
    Q : ndarray (n, n_joints)
        Candidate joint values, internal units.
    K : int
        Poses to choose; 3K ≥ N is needed for a regular information matrix.
    eta : ndarray, optional
        Parameters at which to evaluate the Jacobians (default: the model's).
    at : {'given', 'random'}
        ``random`` evaluates at a random point near ``eta`` (rotations
        σ = 1e-2 rad, translations σ = 1 mm, seed ``seed``). With ``given``,
        a point where all candidates together give a singular information
        matrix (e.g. the PUMA nominal) is replaced by such a random point,
        with a message.
    polish : bool
        Run :func:`exchange_polish` after rounding.
    seed : int
    solver : str, optional
        cvxpy solver for the relaxation.
    """
    from .identifiability import random_near_nominal

    Q = np.atleast_2d(np.asarray(Q, float))
    n = Q.shape[0]
    N = model.n_params
    K = int(K)
    _check_design(kin, K, n, N, at)
    eta = model.eta_nominal if eta is None else np.asarray(eta, float)
    keep = _inside_limits(model, Q, K)
    if keep is not None:  # a pose the robot cannot reach is no candidate (model file v2 limits)
        res = design_poses(kin, model, Q[keep], K, eta, at, polish, seed, solver)
        res.indices = keep[res.indices]
        res.weights = _expand(res.weights, keep, n)
        res.messages = [
            f"{n - keep.size} of the {n} candidate poses are outside the model's joint limits and were left out"
        ] + res.messages
        return res
    msgs: list[str] = []
    from .kinematics import Kinematics

    if n > max(SHORTLIST_ABOVE, SHORTLIST_MAX) and type(kin) is Kinematics:  # plain position rows; the
        # shortlist itself is never shortlisted again
        keep, e_short, note = shortlist(kin, model, Q, K, eta, at, seed)
        msgs.append(note)
        res = design_poses(kin, model, Q[keep], K, e_short, "given", polish, seed, solver)
        res.indices = keep[res.indices]
        res.weights = _expand(res.weights, keep, n)
        res.at = "random" if (at == "random" or e_short is not eta) else res.at
        res.messages = msgs + res.messages
        return res
    where = at
    e_used = random_near_nominal(model, eta, seed) if at == "random" else eta
    Js = pose_jacobians(kin, e_used, Q)
    D = design_scaling(Js, K)
    full = information_logdet(Js, np.arange(n), D)
    A_all = (Js * D).reshape(-1, N)
    s = np.linalg.svd(A_all, compute_uv=False)
    if at == "given" and (not np.isfinite(full) or s[-1] < 1e-8 * s[0]):
        e_used = random_near_nominal(model, eta, seed)
        Js = pose_jacobians(kin, e_used, Q)
        D = design_scaling(Js, K)
        where = "random"
        msgs.append(
            "the Jacobians are singular at the given parameters (every pose set is rank deficient "
            "there); evaluated them at a random point near them instead (rotations σ 1e-2 rad, "
            f"translations σ 1 mm, seed {seed})"
        )
        s = np.linalg.svd((Js * D).reshape(-1, N), compute_uv=False)
    if s[-1] < 1e-8 * s[0]:
        raise ValueError(
            f"the {n} candidate poses together do not determine the {N} parameters "
            f"(σmin/σmax of the stacked column-normalised J = {s[-1] / s[0]:.2g}); "
            "the model is structurally unidentifiable from these poses: "
            "run 'casadical identifiability' on them"
        )
    As = Js * D
    lam, info = d_optimal_relaxation(As, K, solver)
    idx0 = round_design(lam, K)
    ld0 = information_logdet(As, idx0)
    idx, swaps = exchange_polish(As, idx0) if polish else (idx0, 0)
    ld = information_logdet(As, idx)
    eff = math.exp((ld - info["logdet"]) / N) if np.isfinite(ld) else 0.0
    return DesignResult(idx, K, ld, ld0, info["logdet"], min(eff, 1.0), lam, e_used, where, swaps, info["solver"], msgs)


#: candidate sets larger than this are first shortlisted by :func:`shortlist`
SHORTLIST_ABOVE = 2000
#: at most this many candidates go to the relaxation after shortlisting
SHORTLIST_MAX = 200


def _expand(lam: np.ndarray, keep: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros(n)
    out[keep] = lam
    return out


def shortlist(
    kin: Kinematics, model: RobotModel, Q: np.ndarray, K: int, eta: np.ndarray, at: str, seed: int
) -> tuple[np.ndarray, np.ndarray, str]:
    """The most informative candidates, for the relaxation and exchange: (indices, η used, message).

    Two streaming passes over the candidates (compiled chunks, memory
    independent of their number): the information matrix of all of them,
    H = Σ (J_i D)ᵀ(J_i D) (D the column scaling of :func:`design_scaling`),
    then each candidate's variance function d_i = tr((J_i D) H⁻¹ (J_i D)ᵀ) —
    its contribution to log det at the uniform design, the quantity
    Fedorov's exchange algorithm ranks candidates by. The ``max(5 K, 100)``
    largest are kept (at most :data:`SHORTLIST_MAX`: the cvxpy relaxation
    takes seconds for 200 candidates, and Clarabel failed on 400 here, SCS
    then taking minutes).
    """
    from .batch import normal_matrix, pose_jacobian_chunks
    from .identifiability import random_near_nominal

    n, N = Q.shape[0], model.n_params
    e_used = random_near_nominal(model, eta, seed) if at == "random" else eta
    G = normal_matrix(kin, e_used, Q)
    lam = np.linalg.eigvalsh(G / np.outer(np.sqrt(np.diag(G)), np.sqrt(np.diag(G))))
    if at == "given" and lam[0] < 1e-14 * lam[-1]:  # singular at the given point (as in design_poses)
        e_used = random_near_nominal(model, eta, seed)
        G = normal_matrix(kin, e_used, Q)
    dg = np.diag(G)
    if np.any(dg <= 0):
        raise ValueError(
            f"the {n} candidate poses do not move parameter(s) "
            f"{[model.names[i] for i in np.flatnonzero(dg <= 0)]}: the model is structurally "
            "unidentifiable from these poses: run 'casadical identifiability' on them"
        )
    D = 1.0 / np.sqrt(dg)
    H = D[:, None] * G * D[None, :]
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        raise ValueError(
            f"the {n} candidate poses together do not determine the {N} parameters "
            "(singular information matrix); run 'casadical identifiability' on them"
        ) from None
    L_keep = min(max(5 * K, 100), SHORTLIST_MAX, n)
    best_i = np.zeros(0, int)
    best_d = np.zeros(0)
    for a, J in pose_jacobian_chunks(kin, e_used, Q):
        A = (J * D).reshape(-1, N)  # (3C, N)
        Y = np.linalg.solve(L, A.T)  # L⁻¹ A_iᵀ, so d_i = ‖·‖²
        d = (Y * Y).reshape(N, -1, 3).sum(axis=(0, 2))
        best_i = np.concatenate([best_i, a + np.arange(d.size)])
        best_d = np.concatenate([best_d, d])
        if best_d.size > L_keep:
            top = np.argpartition(-best_d, L_keep - 1)[:L_keep]
            best_i, best_d = best_i[top], best_d[top]
    keep = np.sort(best_i)
    where = "" if e_used is eta else " (at a random point near the given parameters: singular there)"
    note = (
        f"{n} candidates: shortlisted the {keep.size} with the largest information contribution "
        f"(variance function at the uniform design){where}, then relaxation and exchange on those"
    )
    return keep, e_used, note
