"""Identifiability and observability of a pose set.

For the stacked position Jacobian J (3M × N) of M poses:

* singular values of J, of the column-normalised J and of the two-step
  pseudo-Jacobian J_p (eq. 4.8);
* the observability indices of the calibration literature, computed from
  the singular values σ₁ ≥ … ≥ σ_L (L = number of columns):

  ========  ==================================  ===========================
  index     definition                          reference
  ========  ==================================  ===========================
  O1        (σ₁σ₂…σ_L)^(1/L) / √m               Borm & Menq (1991)
  O2        σ_L / σ₁  (1 / condition number)    Driels & Pathre (1990)
  O3        σ_L                                 Nahvi et al. (1994)
  O4        σ_L² / σ₁  (noise amplification)    Nahvi & Hollerbach (1996)
  O5        1 / Σᵢ 1/σᵢ                         Sun & Hollerbach (2008)
  ========  ==================================  ===========================

  with **m = M, the number of poses** (Borm & Menq's "number of
  measurements"; some authors use the number of rows 3M instead, which
  divides O1 by a further √3);
* numerically unidentifiable directions: right singular vectors of the
  column-normalised J whose singular value is below ``rtol`` (default
  :data:`NULL_RTOL`) times the largest, named in parameter terms;
* :func:`structural_rank`: the rank at random parameter values near
  nominal, which tells a singular *start* (e.g. the PUMA's nominal
  parameters, where the tool point lies on joint six's axis) from a model
  that is *structurally* unidentifiable (rank deficient everywhere).

The rank and the null directions are computed on the column-normalised J
(unit-free, invariant to the choice of units) and mapped back to parameter
changes in internal units (rad, mm).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from .conditioning import column_norm_scaling, pseudo_jacobian
from .limits import DENSE_POSES, RANK_POSES
from .model import RobotModel

if TYPE_CHECKING:  # pragma: no cover
    from .kinematics import Kinematics

__all__ = [
    "NULL_RTOL",
    "numerical_rank",
    "dependent_parameters",
    "observability_indices",
    "Direction",
    "unidentifiable_directions",
    "StructuralRank",
    "structural_rank",
    "random_near_nominal",
    "IdentifiabilityReport",
    "identifiability_report",
    "OBSERVABILITY_INDEX_INFO",
    "NEAR_RTOL",
    "nearly_unidentifiable",
    "near_message",
    "GAUGES",
    "setup_gauge",
]

#: relative tolerance σ/σmax (column-normalised J) below which a direction is unidentifiable
NULL_RTOL = 1e-8
#: ... and between NULL_RTOL and this, *nearly* unidentifiable: J has full rank, but measurement noise is
#: amplified more than 10⁵× along it (the iCub URDF's π rounded to 3.1416 gives 1e-7; the thesis PUMA's
#: weakest direction is 2e-3, the GMF's 4e-2)
NEAR_RTOL = 1e-5
#: poses (a fixed random subset) deciding the structural rank above ``GRAM_POSES``
RANK_SUBSET = RANK_POSES
#: above this many poses :func:`identifiability_report` works from JᵀJ (chunked), never from J itself
GRAM_POSES = DENSE_POSES

#: index → (formula, reference)
OBSERVABILITY_INDEX_INFO = {
    "O1": ("(prod sigma_i)^(1/L)/sqrt(m), m = number of poses", "Borm & Menq 1991"),
    "O2": ("sigma_min/sigma_max", "Driels & Pathre 1990"),
    "O3": ("sigma_min", "Nahvi, Hollerbach & Hayward 1994"),
    "O4": ("sigma_min^2/sigma_max (noise amplification index)", "Nahvi & Hollerbach 1996"),
    "O5": ("1/sum(1/sigma_i)", "Sun & Hollerbach 2008"),
}


def observability_indices(singular_values: npt.ArrayLike, m: int) -> dict[str, float]:
    """Observability indices O1–O5 from the singular values of a Jacobian.

    Parameters
    ----------
    singular_values : sequence of float
        σ₁ ≥ … ≥ σ_L (any order is accepted; all L are used).
    m : int
        Number of poses (used by O1 only).

    Returns
    -------
    dict
        ``O1`` … ``O5``; all are 0 when σ_min = 0. Units: O1, O3, O5 have
        the units of the singular values, O2 is dimensionless, O4 has
        those units too (σ²/σ).
    """
    s = np.sort(np.abs(np.asarray(singular_values, float).ravel()))[::-1]
    if s.size == 0:
        raise ValueError("no singular values")
    if m <= 0:
        raise ValueError(f"m (number of poses) must be positive, got {m}")
    smax, smin = float(s[0]), float(s[-1])
    if smin <= 0:
        return {"O1": 0.0, "O2": 0.0, "O3": 0.0, "O4": 0.0, "O5": 0.0}
    return {
        "O1": float(np.exp(np.mean(np.log(s)))) / float(np.sqrt(m)),
        "O2": smin / smax,
        "O3": smin,
        "O4": smin**2 / smax,
        "O5": float(1.0 / np.sum(1.0 / s)),
    }


@dataclass
class Direction:
    """A (numerically) unidentifiable direction in parameter space.

    Attributes
    ----------
    sigma_rel : float
        Its singular value over the largest (column-normalised J).
    vector : ndarray (N,)
        Parameter change δη in internal units (rad, mm), scaled so that the
        coefficient of the leading parameter is 1.
    scaled_vector : ndarray (N,)
        The unit right singular vector of the column-normalised J (the
        weight of each parameter, unit-free).
    terms : list of (name, coefficient)
        Parameters with the largest scaled components, coefficients from
        :attr:`vector` (internal units per unit of the leading parameter).
    text : str
        E.g. ``j6.rx - 56·j6.ty`` : δη along this direction leaves every
        predicted position unchanged to first order.
    """

    sigma_rel: float
    vector: np.ndarray
    scaled_vector: np.ndarray
    terms: list[tuple[str, float]] = field(default_factory=list)
    text: str = ""


def _describe(
    v_scaled: np.ndarray, d: np.ndarray, names: Sequence[str], max_terms: int, min_weight: float
) -> tuple[np.ndarray, list[tuple[str, float]], str]:
    order = np.argsort(-np.abs(v_scaled))
    lead = int(order[0])
    vec = d * v_scaled
    vec = vec / vec[lead]
    keep = [int(i) for i in order[:max_terms] if abs(v_scaled[i]) >= min_weight * abs(v_scaled[lead])]
    terms = [(names[i], float(vec[i])) for i in keep]
    parts = []
    for k, (nm, c) in enumerate(terms):
        if k == 0:
            parts.append(nm)
        else:
            parts.append(f"{'-' if c < 0 else '+'} {abs(c):.3g}·{nm}")
    rest = int(np.sum(np.abs(v_scaled) >= 1e-3 * abs(v_scaled[lead]))) - len(keep)
    text = " ".join(parts) + (f" (+{rest} smaller terms)" if rest > 0 else "")
    return vec, terms, text


def _pivot_columns(A: np.ndarray, k: int) -> np.ndarray:
    """The first ``k`` column pivots of a QR factorisation with column pivoting of A (Businger–Golub).

    Each step takes the column with the largest norm orthogonal to the
    columns taken so far (the first on ties), as LAPACK's ``geqp3`` behind
    ``scipy.linalg.qr(A, pivoting=True)`` does. Written out for the small
    k × N null-space bases here: importing scipy.linalg cost ~0.2 s of every
    ``casadical calibrate`` start, which needs nothing else from it
    (tests/test_identifiability.py compares the pivots with scipy's).
    """
    R = np.array(A, float, copy=True)
    piv: list[int] = []
    for _ in range(min(k, *R.shape)):
        norms = np.einsum("ij,ij->j", R, R)
        norms[piv] = -1.0
        j = int(np.argmax(norms))
        piv.append(j)
        q = R[:, j] / np.sqrt(norms[j]) if norms[j] > 0 else np.zeros(R.shape[0])
        for _ in range(2):  # twice: orthogonal to working precision
            R -= np.outer(q, q @ R)
    return np.array(piv, dtype=int)


def unidentifiable_directions(
    J: np.ndarray,
    names: Sequence[str],
    rtol: float = NULL_RTOL,
    max_terms: int = 4,
    min_weight: float = 0.05,
    above: float = -1.0,
) -> list[Direction]:
    """Null-space directions of J, named in parameter terms.

    Parameters
    ----------
    J : ndarray (m, N)
    names : sequence of str
        Parameter names (columns of J).
    rtol : float
        A right singular vector of the column-normalised J is null when its
        singular value is ≤ ``rtol``·σmax (or J has fewer rows than columns).
    max_terms : int
        At most this many parameters are named per direction.
    min_weight : float
        Parameters whose scaled component is below this fraction of the
        leading one are not named.
    above : float
        Only singular values above ``above``·σmax (for the nearly
        unidentifiable band, :func:`nearly_unidentifiable`).

    Returns
    -------
    list of Direction
        Weakest first. When the null space has dimension k > 1, the basis
        is rotated (QR with column pivoting) so that each direction has a
        leading parameter of its own that the others do not contain; then
        ``sigma_rel`` is that of the k-th weakest singular vector, for
        reference only.
    """
    J = np.asarray(J, float)
    if J.shape[1] != len(names):
        raise ValueError(f"J has {J.shape[1]} columns but {len(names)} names were given")
    d = column_norm_scaling(J)
    A = J * d
    # only V is needed: the full U of a tall J (3M × 3M) would cost O(M²) memory
    _, s, Vt = np.linalg.svd(A, full_matrices=A.shape[0] < A.shape[1])
    N = J.shape[1]
    sv = np.zeros(N)
    sv[: s.size] = s[:N]
    smax = sv[0] if sv.size else 0.0
    null = [k for k in range(N - 1, -1, -1) if above < (sv[k] / smax if smax > 0 else 0.0) <= rtol]
    if not null:
        return []
    rel = np.array([sv[k] / smax if smax > 0 else 0.0 for k in null])
    V = Vt[null].T  # N × k, weakest first
    k = V.shape[1]
    if k > 1:
        # a readable basis of the same subspace: each direction has its own
        # leading parameter (coefficient 1) absent from the other directions
        piv = _pivot_columns(V.T, k)
        B = V @ np.linalg.inv(V[piv[:k], :])
        V = B / np.linalg.norm(B, axis=0)
    out = []
    for j in range(k):
        vec, terms, text = _describe(V[:, j], d, names, max_terms, min_weight)
        out.append(Direction(float(rel[j]), vec, V[:, j].copy(), terms, text))
    return out


def nearly_unidentifiable(
    J: np.ndarray, names: Sequence[str], rtol: float = NEAR_RTOL, null_rtol: float = NULL_RTOL
) -> list[Direction]:
    """Directions whose relative singular value (column-normalised J) lies in (``null_rtol``, ``rtol``].

    J has full rank, so nothing is fixed automatically, but the data hardly
    determines these combinations: their estimates follow the noise
    (standard errors ≥ 10⁵ × those of the best determined one) and solvers
    crawl along them.
    """
    return unidentifiable_directions(J, names, rtol=rtol, above=null_rtol)


def near_message(dirs: Sequence[Direction], rtol: float = NEAR_RTOL) -> str:
    """One sentence naming nearly unidentifiable directions, their parameters and the remedy."""
    shown = "; ".join(f"{d.text} (σ/σmax = {d.sigma_rel:.1e})" for d in dirs[:6])
    more = f" and {len(dirs) - 6} more" if len(dirs) > 6 else ""
    leads = ",".join(dict.fromkeys(d.terms[0][0] for d in dirs))
    return (
        f"{len(dirs)} nearly unidentifiable direction(s) (relative singular value of the column-normalised J "
        f"below {rtol:g}: full rank, but the data hardly determines them and their estimates follow the "
        f"noise): {shown}{more}. Remedy: fix one parameter of each at its nominal value, e.g. --fixed {leads} "
        "(almost parallel or aligned axes, e.g. a URDF's rounded π, make such pairs; priors on the "
        "parameters are the other remedy, once available), or measure poses that excite them"
    )


def random_near_nominal(
    model: RobotModel,
    eta: np.ndarray | None = None,
    seed: int = 0,
    rot_sigma_rad: float = 1e-2,
    trans_sigma_mm: float = 1.0,
) -> np.ndarray:
    """eta + gaussian perturbation: σ = ``rot_sigma_rad`` on rotations, ``trans_sigma_mm`` on translations."""
    rng = np.random.default_rng(seed)
    eta = model.eta_nominal if eta is None else np.asarray(eta, float)
    out = eta.copy()
    out[model.rot_index] += rng.normal(0.0, rot_sigma_rad, model.n_rot)
    out[model.trans_index] += rng.normal(0.0, trans_sigma_mm, model.n_trans)
    return out


@dataclass
class StructuralRank:
    """Rank of J at the given parameters and at random points near them.

    Attributes
    ----------
    n_params : int
    rank_at_eta : int
        Numerical rank of the column-normalised J at the given eta.
    ranks_random : list of int
        Ranks at the random points.
    rank : int
        Structural (generic) rank: the largest rank seen.
    structurally_identifiable : bool
        rank == n_params.
    singular_at_eta : bool
        rank_at_eta < rank: the given point is a singular (non-generic) point
        of an otherwise identifiable model.
    directions_at_eta : list of Direction
    directions_structural : list of Direction
        Null directions at the random point of highest rank (empty when
        structurally identifiable).
    rtol : float
    verdict : str
    """

    n_params: int
    rank_at_eta: int
    ranks_random: list[int]
    rank: int
    structurally_identifiable: bool
    singular_at_eta: bool
    directions_at_eta: list[Direction]
    directions_structural: list[Direction]
    rtol: float
    verdict: str = ""


def numerical_rank(J: np.ndarray, rtol: float = NULL_RTOL) -> int:
    """Numerical rank of J: singular values of the column-normalised J above ``rtol``·σmax.

    The one rank definition of casadical: ``casadical identifiability``,
    the automatic fixing in :func:`casadical.solvers.prepare` and the
    ``rank`` of every result use it with the same default tolerance.
    """
    J = np.asarray(J, float)
    if J.size == 0:
        return 0
    A = J * column_norm_scaling(J)
    s = np.linalg.svd(A, compute_uv=False)
    if s.size == 0 or not s[0] > 0:
        return 0
    return int(np.sum(s > rtol * s[0]))


_rank = numerical_rank


def dependent_parameters(J: np.ndarray, names: Sequence[str], rtol: float = NULL_RTOL) -> list[str]:
    """Distinct parameters whose fixing removes J's null space: one per null direction.

    The null basis of the column-normalised J is pivoted (QR with column
    pivoting of its transpose); the pivots are the parameters that carry
    the largest weights in the null space, each a different one.
    """
    J = np.asarray(J, float)
    A = J * column_norm_scaling(J)
    _, s, Vt = np.linalg.svd(A, full_matrices=A.shape[0] < A.shape[1])  # full V only when wide
    N = J.shape[1]
    sv = np.zeros(N)
    sv[: min(s.size, N)] = s[:N]
    smax = sv[0] if sv.size else 0.0
    null = [k for k in range(N) if not (smax > 0 and sv[k] > rtol * smax)]
    if not null:
        return []
    V = Vt[null].T
    piv = _pivot_columns(V.T, len(null))
    return [names[int(i)] for i in sorted(piv[: len(null)])]


def structural_rank(
    kin: Kinematics,
    model: RobotModel,
    Q: np.ndarray,
    eta: np.ndarray | None = None,
    n_samples: int = 3,
    rot_sigma_rad: float = 1e-2,
    trans_sigma_mm: float = 1.0,
    seed: int = 0,
    rtol: float = NULL_RTOL,
) -> StructuralRank:
    """Tell a singular start from a structurally unidentifiable model.

    The rank of J is evaluated at ``eta`` (default: the model's values) and
    at ``n_samples`` random points ``eta + N(0, σ)`` (σ = ``rot_sigma_rad``
    on rotations, ``trans_sigma_mm`` on translations; seeds ``seed``,
    ``seed + 1``, …). A rank deficiency that persists at random points is
    structural (redundant parameters, or data that cannot see them); one
    that disappears is a property of the particular parameter values.

    Parameters
    ----------
    kin : Kinematics
    model : RobotModel
    Q : ndarray (M, n)
        Joint values, internal units.
    eta : ndarray, optional
    n_samples : int
    rot_sigma_rad, trans_sigma_mm : float
    seed : int
    rtol : float
        Rank tolerance relative to σmax of the column-normalised J.
    """
    eta = model.eta_nominal if eta is None else np.asarray(eta, float)
    _, J0 = kin.jacobian_batch(eta, Q)
    r0 = _rank(J0, rtol)
    ranks, best_J, best_r = [], None, -1
    for k in range(n_samples):
        e = random_near_nominal(model, eta, seed + k, rot_sigma_rad, trans_sigma_mm)
        _, Jk = kin.jacobian_batch(e, Q)
        rk = _rank(Jk, rtol)
        ranks.append(rk)
        if rk > best_r:
            best_r, best_J = rk, Jk
    rank = max([r0] + ranks)
    N = model.n_params
    dirs0 = unidentifiable_directions(J0, model.names, rtol)
    dirs_s = unidentifiable_directions(best_J, model.names, rtol) if (best_J is not None and rank < N) else []
    if best_J is None and rank < N:
        dirs_s = dirs0
    structural = rank == N
    singular = r0 < rank
    if structural and not singular:
        verdict = f"identifiable: J has full rank {N} at the given parameters and at random points near them"
    elif structural:
        verdict = (
            f"singular start: J has rank {r0} < {N} at the given parameters but full rank {N} at random "
            f"points near them; the model is structurally identifiable and the deficiency "
            f"is a property of these parameter values (evaluate J elsewhere, e.g. at the solution)"
        )
    else:
        verdict = (
            f"structurally unidentifiable: J has rank {rank} < {N} even at random parameters near "
            f"the given ones ({N - rank} redundant direction(s)); fix or remove parameters along "
            f"the directions listed"
        )
    return StructuralRank(N, r0, ranks, rank, structural, singular, dirs0, dirs_s, rtol, verdict)


@dataclass
class IdentifiabilityReport:
    """Everything :func:`identifiability_report` computes for one pose set.

    Attributes
    ----------
    M : int
        Number of poses.
    names : list of str
    eta : ndarray
        Parameters at which J was evaluated (internal units).
    sv_J : ndarray
        Singular values of J (mixed units: mm/rad for rotational, mm/mm for
        translational columns).
    sv_J_scaled : ndarray
        Singular values of the column-normalised J (dimensionless).
    sv_Jp : ndarray
        Singular values of J_p (mm/rad).
    indices : dict
        ``{'J': {...}, 'J_scaled': {...}, 'Jp': {...}}`` of O1–O5.
    structural : StructuralRank
    """

    M: int
    names: list[str]
    eta: np.ndarray
    sv_J: np.ndarray
    sv_J_scaled: np.ndarray
    sv_Jp: np.ndarray
    indices: dict[str, dict[str, float]]
    structural: StructuralRank
    near: list = field(default_factory=list)

    def table(self):
        """Long table: one row per singular value and index, with units."""
        import pandas as pd

        units = {"J": "mixed (mm/rad, mm/mm)", "J_scaled": "1 (column-normalised)", "Jp": "mm/rad"}
        rows = []
        for mat, sv in (("J", self.sv_J), ("J_scaled", self.sv_J_scaled), ("Jp", self.sv_Jp)):
            for i, v in enumerate(sv, start=1):
                rows.append(
                    {
                        "matrix": mat,
                        "quantity": f"sigma_{i}",
                        "value": float(v),
                        "unit": units[mat],
                        "definition": f"singular value {i} of {mat} ({self.M} poses)",
                    }
                )
            for k, v in self.indices.get(mat, {}).items():
                unit = "1" if k == "O2" else units[mat]
                f, ref = OBSERVABILITY_INDEX_INFO[k]
                rows.append(
                    {"matrix": mat, "quantity": k, "value": float(v), "unit": unit, "definition": f"{f}; {ref}"}
                )
        st = self.structural
        rows.append(
            {
                "matrix": "J_scaled",
                "quantity": "rank_at_eta",
                "value": st.rank_at_eta,
                "unit": "count",
                "definition": f"numerical rank, rtol {st.rtol:g} of sigma_max",
            }
        )
        rows.append(
            {
                "matrix": "J_scaled",
                "quantity": "structural_rank",
                "value": st.rank,
                "unit": "count",
                "definition": f"max rank at given and {len(st.ranks_random)} random near-nominal points",
            }
        )
        rows.append(
            {
                "matrix": "J_scaled",
                "quantity": "n_params",
                "value": st.n_params,
                "unit": "count",
                "definition": "number of identified parameters",
            }
        )
        for prefix, dirs in (
            ("null_direction", st.directions_at_eta),
            ("structural_null_direction", st.directions_structural),
        ):
            for k, d in enumerate(dirs, start=1):
                rows.append(
                    {
                        "matrix": "J_scaled",
                        "quantity": f"{prefix}_{k}",
                        "value": d.sigma_rel,
                        "unit": "1 (sigma/sigma_max)",
                        "definition": d.text + " (internal units rad, mm)",
                    }
                )
        for k, d in enumerate(self.near, start=1):
            rows.append(
                {
                    "matrix": "J_scaled",
                    "quantity": f"near_direction_{k}",
                    "value": d.sigma_rel,
                    "unit": "1 (sigma/sigma_max)",
                    "definition": f"nearly unidentifiable (sigma/sigma_max in "
                    f"({NULL_RTOL:g}, {NEAR_RTOL:g}]): {d.text} (internal units rad, mm)",
                }
            )
        return pd.DataFrame(rows, columns=["matrix", "quantity", "value", "unit", "definition"])


def identifiability_report(
    kin: Kinematics,
    model: RobotModel,
    Q: np.ndarray,
    eta: np.ndarray | None = None,
    rtol: float = NULL_RTOL,
    n_samples: int = 3,
    seed: int = 0,
) -> IdentifiabilityReport:
    """Singular values, observability indices and null directions at ``eta``.

    Parameters
    ----------
    kin : Kinematics
    model : RobotModel
    Q : ndarray (M, n)
        Joint values in internal units.
    eta : ndarray, optional
        Default: the model's values.
    rtol, n_samples, seed
        As in :func:`structural_rank`.
    """
    eta = model.eta_nominal if eta is None else np.asarray(eta, float)
    Q = np.atleast_2d(np.asarray(Q, float))
    M = Q.shape[0]
    N = model.n_params
    Qr = Q
    from .kinematics import Kinematics

    if M > GRAM_POSES and type(kin) is Kinematics:  # plain position rows (not the stacked orientation rows)
        svJ, svS, svP = _singular_values_gram(kin, model, eta, Q)
        # structural rank: generic, so a fixed random subset of the poses decides it
        Qr = Q[np.sort(np.random.default_rng(seed).choice(M, RANK_SUBSET, replace=False))]
    else:
        _, J = kin.jacobian_batch(eta, Q)
        svJ = np.linalg.svd(J, compute_uv=False)
        svS = np.linalg.svd(J * column_norm_scaling(J), compute_uv=False)
        r, t = model.split(eta)
        if model.n_rot:
            Jp, _, _ = pseudo_jacobian(kin, r, t, Q)
            svP = np.linalg.svd(Jp, compute_uv=False)
        else:
            svP = np.zeros(0)

    def pad(s: np.ndarray, n: int) -> np.ndarray:  # fewer rows than columns → zero singular values
        out = np.zeros(n)
        out[: min(n, s.size)] = s[:n]
        return out

    svJ, svS, svP = pad(svJ, N), pad(svS, N), pad(svP, model.n_rot)
    ind = {"J": observability_indices(svJ, M), "J_scaled": observability_indices(svS, M)}
    if svP.size:
        ind["Jp"] = observability_indices(svP, M)
    st = structural_rank(kin, model, Qr, eta, n_samples=n_samples, seed=seed, rtol=rtol)
    near: list = []
    if st.rank_at_eta == N and svS.size and svS[-1] <= NEAR_RTOL * svS[0]:
        _, Jr = kin.jacobian_batch(eta, Qr)  # Qr: all poses, or the fixed subset above GRAM_POSES
        near = nearly_unidentifiable(Jr, model.names, null_rtol=rtol)
    return IdentifiabilityReport(M, list(model.names), eta, svJ, svS, svP, ind, st, near)


def _singular_values_gram(kin: Kinematics, model: RobotModel, eta: np.ndarray, Q: np.ndarray):
    """Singular values of J, of the column-normalised J and of J_p from G = JᵀJ (chunked, compiled).

    J = [∂p/∂r, ∂p/∂t] = [D, R_B], so J_pᵀJ_p = D P⊥ D is the Schur complement
    G_rr − G_rt G_tt⁻¹ G_tr. Singular values below about 10⁻⁷ of the largest
    are not resolved through G (they come out as ~0).
    """
    from .batch import normal_matrix

    G = normal_matrix(kin, eta, Q)

    def sv(A):
        return np.sqrt(np.clip(np.linalg.eigvalsh(0.5 * (A + A.T))[::-1], 0.0, None))

    dg = np.diag(G)
    d = np.where(dg > 0, 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0)), 1.0)
    ri, ti = model.rot_index, model.trans_index
    if model.n_rot and model.n_trans:
        Grt = G[np.ix_(ri, ti)]
        svP = sv(G[np.ix_(ri, ri)] - Grt @ np.linalg.lstsq(G[np.ix_(ti, ti)], Grt.T, rcond=None)[0])
    elif model.n_rot:
        svP = sv(G)
    else:
        svP = np.zeros(0)
    return sv(G), sv(d[:, None] * G * d[None, :]), svP


# -- setups without a measuring instrument: the similarity gauge (fixed points, planes) ----------------------

#: the transformations of all tool points a setup's rows may not see: a rigid motion of the base and a scale
GAUGES = ("translation", "rotation", "scale")


def _gauge_fields(P: np.ndarray, gauges: Sequence[str]) -> np.ndarray:
    """Columns (3M × k): the change of the points P (M, 3) under each generator of ``gauges``."""
    M, cols = len(P), []
    if "translation" in gauges:
        cols += [np.tile(np.eye(3)[a], M) for a in range(3)]
    if "rotation" in gauges:
        cols += [np.cross(np.eye(3)[a], P).ravel() for a in range(3)]
    if "scale" in gauges:
        cols.append(P.ravel())
    return np.column_stack(cols) if cols else np.zeros((3 * M, 0))


def setup_gauge(
    model: RobotModel, setups: Sequence, has_main: bool, fixed: Sequence[str] = (), seed: int = 0
) -> tuple[list[str], str] | None:
    """Robot parameters to fix because no row sees a rigid motion (and the scale) of all tool points.

    Each setup declares the transformations of the tool points its rows are invariant to
    (``invariant_under``, a subset of :data:`GAUGES`; e.g. sockets without a known distance: all three,
    as their unknown locations follow the points); measured points (``has_main``) see all of them. For the
    transformations every row is blind to, the directions of the robot's parameters whose effect on the
    tool points is such a transformation cannot be determined by any data of these setups: they are not
    null directions of the Jacobian at a point that does not fit the data (there the residual itself moves
    with them), so :func:`casadical.problem.prepare_setups` fixes them up front. Returns (names to fix,
    a message saying what cannot be determined and what was fixed for it), or None.
    """
    gauges = set(GAUGES)
    for s in setups:
        gauges &= set(getattr(s, "invariant_under", ()))
    if has_main or not setups or not gauges:
        return None
    from .kinematics import Kinematics

    robot = model.chain_only()
    known = [n for n in fixed if n in robot.names]
    robot = robot.with_known(known) if known else robot
    if robot.n_params == 0:
        return None
    lim = robot.joint_limits
    rng = np.random.default_rng(seed)
    lo = np.array([-np.pi if e.kind == "R" else -100.0 for e in robot.joints]) if lim is None else lim[:, 0]
    hi = -lo if lim is None else lim[:, 1]
    lo, hi = np.where(np.isfinite(lo), lo, -np.pi), np.where(np.isfinite(hi), hi, np.pi)
    Q = rng.uniform(lo, hi, (max(60, 2 * robot.n_params), robot.n_joints))
    kin = Kinematics(robot, frozenset(robot.tool_groups[1:]))
    p, J = kin.jacobian_batch(robot.eta_nominal, Q)
    order = [g for g in GAUGES if g in gauges]
    S = _gauge_fields(p.reshape(-1, 3), order)
    U = np.linalg.qr(S)[0]
    D = column_norm_scaling(J)
    A = (J - U @ (U.T @ J)) * D  # what of each parameter's effect is not a rigid motion/scale of the points
    _, sv, Vt = np.linalg.svd(A, full_matrices=True)
    sv = np.concatenate([sv, np.zeros(A.shape[1] - sv.size)])
    _, sj, Vj = np.linalg.svd(J * D, full_matrices=True)
    tol = NULL_RTOL * max(float(sj[0]) if sj.size else 0.0, 1e-300)
    null = Vt[sv <= tol]
    own = Vj[np.concatenate([sj, np.zeros(J.shape[1] - sj.size)]) <= tol]  # the chain's own null directions
    if own.size:  # the gauge's directions only: null(A) without null(J) (fixed by the rank check anyway)
        null = null - (null @ own.T) @ own
        u, s2, vt = np.linalg.svd(null, full_matrices=False)
        null = vt[s2 > 1e-6]
    k = len(null)
    piv = _pivot_columns(null, k) if k else np.zeros(0, int)
    names = [robot.names[int(i)] for i in sorted(piv[:k])]
    if not names:
        return None
    what = {"translation": "translation", "rotation": "rotation", "scale": "scale"}
    lost = ", ".join(what[g] for g in order)
    base = "the base transform" if {"translation", "rotation"} & gauges else ""
    scale = "the scale" if "scale" in gauges else ""
    msg = (
        f"{' and '.join(x for x in (base, scale) if x)} cannot be determined by these rows "
        f"({'; '.join(s.describe() for s in setups)}: no measured point, so no row sees a {lost} of all tool "
        f"points): fixed at nominal {names}"
        + (
            "; every calibrated length is relative to the fixed one(s): give a known distance (--distance) "
            "to determine the scale"
            if "scale" in gauges
            else "; the calibrated chain is right up to the base transform"
        )
    )
    return names, msg
