"""Priors toward the nominal values: a MAP estimate as extra rows of the same separable system.

A prior on parameter i is one row (μ_i − η_i)/σ_i (measured − predicted, with
the nominal value μ_i as the "measurement"): the fit then minimises
‖W(y − f(η))‖² + Σ ((η_i − μ_i)/σ_i)², the maximum a posteriori estimate for
Gaussian measurement noise and a Gaussian prior N(μ, σ²) on each parameter.

The rows keep the separable structure: a prior on a translation is linear in
t (``uses_translations``: R has a 1 on that translation's column, y = μ,
c = 0, weight 1/σ), so two-step and varpro project it out with the robot's
translations; a prior on a rotation is a row without t (ρ = (μ − r)/σ,
D = ∂(prediction)/∂r = 1/σ on its column). The rows belong to no pose
(pose index −1) and are labelled ``prior:NAME``.

Units: σ is in file units (deg, mm) and the rows are in σ units, so the
measurement rows must be in σ units too: a prior needs the measurement σ
(``--sigma-pos`` or the ``sigma_pos_mm`` column; with orientation rows also
``--sigma-rot``). Without it the balance between the data and the prior would
be 1 mm against one prior σ, a meaningless weight: :func:`check_measurement_sigma`
refuses it (an estimate from a fit without the prior fails exactly where a
prior is needed, the nearly singular case).

Sources (:func:`prior_sigmas`): the model file v2 ``sigma=`` annotations
(:attr:`casadical.model.RobotModel.priors`), ``--prior-rot DEG`` /
``--prior-trans MM`` (every parameter of that kind except the base block,
whose nominal value is arbitrary: it says where the robot stands, not what it
is) and ``--prior NAME=SIGMA[,…]``; flags win over the file, a named prior
over a kind-wide one. Only free parameters get a row (a fixed one is known).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from .base import Observation
from .setup import KinematicsFor, Setup

if TYPE_CHECKING:  # pragma: no cover
    from ..model import RobotModel

__all__ = [
    "PriorSetup",
    "PriorTranslations",
    "PriorRotations",
    "prior_sigmas",
    "parse_prior_list",
    "base_names",
    "check_measurement_sigma",
    "prior_setups_of",
    "prior_extras",
    "prior_dominated",
    "DOMINATED_RATIO",
    "PRIOR_LABEL",
]

#: a parameter is prior-dominated when its posterior σ exceeds the prior σ / √2 (the data add less
#: information about it than the prior: 1/σ_post² < 2/σ_prior²)
DOMINATED_RATIO = 1.0 / math.sqrt(2.0)
#: row label prefix of a prior row
PRIOR_LABEL = "prior:"


class _PriorRows(Observation):
    """Rows (μ − η)/σ of some free parameters (``idx``: their positions in the free η; ``col``: in t or r)."""

    kind: ClassVar[str] = "prior"

    def __init__(
        self,
        names: list[str],
        idx: np.ndarray,
        col: np.ndarray,
        n_cols: int,
        n_free: int,
        mu: np.ndarray,
        sigma: np.ndarray,
    ) -> None:
        super().__init__(len(names))
        self.names = list(names)
        self.idx, self.col = np.asarray(idx, int), np.asarray(col, int)
        self.n_cols, self.n_free = int(n_cols), int(n_free)
        self.mu, self.sigma = np.asarray(mu, float), np.asarray(sigma, float)

    @classmethod
    def rows_per_pose(cls) -> int:
        return 1

    @property
    def labels(self) -> np.ndarray:
        return np.array([PRIOR_LABEL + n for n in self.names])

    @property
    def pose(self) -> np.ndarray:
        return np.full(self.M, -1, dtype=int)

    @property
    def weights(self) -> np.ndarray:
        return 1.0 / self.sigma

    def residual(self, kin, eta: np.ndarray, Q: np.ndarray) -> np.ndarray:
        return (self.mu - np.asarray(eta, float)[self.idx]) / self.sigma

    def jacobian(self, kin, eta: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        J = np.zeros((self.M, self.n_free))
        J[np.arange(self.M), self.idx] = -1.0 / self.sigma
        return self.residual(kin, eta, Q), J

    def _unit_columns(self) -> np.ndarray:
        A = np.zeros((self.M, self.n_cols))
        A[np.arange(self.M), self.col] = 1.0
        return A


class PriorTranslations(_PriorRows):
    """Priors on translations: linear rows of the separable system (projected out with t)."""

    uses_translations: ClassVar[bool] = True

    def separable(self, kin, r: np.ndarray, Q: np.ndarray) -> dict[str, Any]:
        return {"R": self._unit_columns(), "c": np.zeros(self.M), "y": self.mu.copy(), "w": 1.0 / self.sigma}

    def drc(self, kin, r: np.ndarray, t: np.ndarray, Q: np.ndarray) -> np.ndarray:
        return np.zeros((self.M, np.asarray(r).size))  # R and c do not depend on r


class PriorRotations(_PriorRows):
    """Priors on rotations: rows without t (their residual and ∂/∂r directly)."""

    uses_translations: ClassVar[bool] = False

    def separable(self, kin, r: np.ndarray, Q: np.ndarray) -> dict[str, Any]:
        rho = (self.mu - np.asarray(r, float)[self.col]) / self.sigma
        return {"rho": rho, "D": self._unit_columns() / self.sigma[:, None]}


class PriorSetup(Setup):
    """Priors N(μ, σ²) on parameters (σ in file units, deg / mm); μ = the model file's values by default.

    Parameters
    ----------
    sigmas : mapping name → σ
        Prior standard deviations in file units (names of the model's parameters).
    mu : mapping name → value, optional
        Prior means in file units; default the free model's values (the nominal).
    """

    kind: ClassVar[str] = "prior"

    def __init__(self, sigmas: Mapping[str, float], mu: Mapping[str, float] | None = None) -> None:
        bad = {n: s for n, s in sigmas.items() if not (isinstance(s, (int, float)) and math.isfinite(s) and s > 0)}
        if bad:
            raise ValueError(f"a prior σ must be a finite number > 0 (deg or mm), got {bad}")
        self.sigmas = {str(n): float(s) for n, s in sigmas.items()}
        self.mu = None if mu is None else {str(n): float(v) for n, v in mu.items()}
        self.used: list[str] = []

    def observations(self, free_model: RobotModel, kinematics: KinematicsFor) -> list[Observation]:
        names = free_model.names
        pos = {n: i for i, n in enumerate(names)}
        free = [n for n in self.sigmas if n in pos]  # a fixed parameter is known: it needs no prior
        self.used = free
        params = free_model.parameters
        out: list[Observation] = []
        for kind, cls, index in (
            ("T", PriorTranslations, free_model.trans_index),
            ("R", PriorRotations, free_model.rot_index),
        ):
            sel = [n for n in free if params[pos[n]].kind == kind]
            if not sel:
                continue
            where = {int(i): k for k, i in enumerate(index)}
            idx = np.array([pos[n] for n in sel])
            conv = math.radians if kind == "R" else float
            mu = [conv(self.mu[n]) if self.mu and n in self.mu else params[pos[n]].internal_value for n in sel]
            sig = [conv(self.sigmas[n]) for n in sel]
            col = np.array([where[int(i)] for i in idx])
            out.append(cls(sel, idx, col, len(index), len(names), np.array(mu), np.array(sig)))
        return out

    def describe(self) -> str:
        n = len(self.used) if self.used else len(self.sigmas)
        return f"priors toward nominal on {n} parameter(s)"


# ---------------------------------------------------------------------------------------------- sources


def parse_prior_list(text: str) -> dict[str, float]:
    """``NAME=SIGMA[,NAME=SIGMA…]`` (σ in deg / mm) as a dict; ValueError naming the bad item."""
    out: dict[str, float] = {}
    for item in (t.strip() for t in str(text).split(",")):
        if not item:
            continue
        name, eq, val = item.partition("=")
        name = name.strip()
        try:
            sig = float(val) if eq else float("nan")
        except ValueError:
            sig = float("nan")
        if not name or not (math.isfinite(sig) and sig > 0):
            raise ValueError(
                f"--prior {item!r}: expected NAME=SIGMA with SIGMA a number > 0 in the parameter's file unit "
                "(deg for rotations, mm for translations), e.g. --prior j2.rx=0.5,tool.tz=2"
            )
        out[name] = sig
    if not out:
        raise ValueError("--prior: expected NAME=SIGMA[,NAME=SIGMA...] (see 'casadical info MODEL' for the names)")
    return out


def base_names(model: RobotModel) -> list[str]:
    """The base block's parameters: the ``base`` group (model file v2), else those before the first joint."""
    if model.base_elements:
        return [e.name for e in model.parameters if e.group == "base"]
    els = model.elements
    first = next((i for i, e in enumerate(els) if e.is_active), len(els))
    return [e.name for e in els[:first] if e.is_identified and not e.is_active]


def prior_sigmas(
    model: RobotModel,
    named: Mapping[str, float] | None = None,
    rot_deg: float | None = None,
    trans_mm: float | None = None,
    use_file: bool = True,
) -> dict[str, float]:
    """Prior σ per parameter (file units), from the model file, the kind-wide flags and the named ones.

    Later sources win: the file's ``sigma=``, then ``rot_deg``/``trans_mm`` on every
    robot parameter of that kind outside the base block (and outside any
    setup's parameters), then ``named`` (old v1 names accepted). An unknown
    name raises ValueError naming it.
    """
    out: dict[str, float] = dict(model.priors) if use_file else {}
    skip = set(base_names(model))
    for kind, val, flag in (("R", rot_deg, "--prior-rot DEG"), ("T", trans_mm, "--prior-trans MM")):
        if val is None:
            continue
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"{flag}: a prior σ must be a finite number > 0, got {val!r}")
        for e in model.parameters:
            if e.kind == kind and e.name not in skip and not e.group.startswith("setup."):
                out[e.name] = float(val)
    if named:
        given = list(named)
        names = model.resolve_names(given)
        unknown = [g for g, n in zip(given, names) if n not in set(model.names)]
        if unknown:
            raise ValueError(
                f"--prior: {unknown} not parameters of {model.source} (names as in 'casadical info MODEL'; "
                f"e.g. {', '.join(model.names[:4])})"
            )
        out.update({n: float(named[g]) for g, n in zip(given, names)})
    return out


def check_measurement_sigma(
    meas, sigma_pos: float | None, sigma_rot: float | None = None, orientation: bool = False
) -> None:
    """Priors are in σ units: the measurement rows must be too (ValueError naming the flag otherwise)."""
    if sigma_pos is None and getattr(meas, "sigma_pos", None) is None and getattr(meas, "p", None) is not None:
        raise ValueError(
            "priors (--prior, --prior-rot, --prior-trans or sigma= in the model file) need the measurement σ, "
            "since a prior σ is weighed against it: give --sigma-pos MM (or the column sigma_pos_mm)"
            + (" and --sigma-rot DEG (or sigma_rot_deg)" if orientation else "")
        )
    if orientation and sigma_rot is None and getattr(meas, "sigma_rot", None) is None:
        raise ValueError(
            "priors with orientation rows need their σ too: give --sigma-rot DEG (or the column sigma_rot_deg)"
        )


# ---------------------------------------------------------------------------------------------- results


def prior_setups_of(prep) -> list[PriorSetup]:
    """The prior setups of a prepared problem."""
    return [s for s in getattr(prep, "setups", ()) or () if isinstance(s, PriorSetup)]


def prior_extras(prep) -> dict[str, Any]:
    """``res.extra`` entries of a fit with priors: ``priors`` (name → σ in file units, free parameters); {} without."""
    setups = prior_setups_of(prep)
    if not setups:
        return {}
    free = set(prep.free_model.names)
    sig: dict[str, float] = {}
    for s in setups:
        sig.update({n: v for n, v in s.sigmas.items() if n in free})
    return {"priors": sig}


def prior_dominated(priors: Mapping[str, float], std_errors: Mapping[str, float]) -> list[str]:
    """Parameters whose posterior σ (standard error, file units) exceeds the prior σ / √2."""
    out = []
    for n, s in priors.items():
        se = std_errors.get(n, float("nan"))
        if se is not None and np.isfinite(se) and se > s * DOMINATED_RATIO:
            out.append(n)
    return out


# ---------------------------------------------------------------------------------------- identifiability


def posterior_identifiability(
    kin, model: RobotModel, Q: np.ndarray, eta: np.ndarray, setup: PriorSetup, sigma_pos_mm: float | None, rtol: float
) -> dict[str, Any]:
    """Rank and condition of the data rows (in σ units) stacked with the prior rows, at ``eta``.

    ``kin`` gives the data rows: plain positions in mm (divided here by
    ``sigma_pos_mm``) or weighted rows (a ``StackedKinematics``, already in σ
    units). Returns ``rank``, ``n``, ``cond`` (σmax/σmin of the stacked J),
    ``cond_scaled`` (column-normalised), ``posterior`` (name → posterior σ in
    file units, (JᵀJ)⁻¹ with σ known) and ``dominated`` (posterior σ > prior σ/√2).
    """
    from ..conditioning import column_norm_scaling
    from ..identifiability import numerical_rank

    stacked = getattr(kin, "rows_per_pose", 3) != 3
    if not stacked and sigma_pos_mm is None:
        raise ValueError(
            "identifiability with priors needs the measurement σ, since a prior σ is weighed against it: "
            "give --sigma-pos MM"
        )
    _, J = kin.jacobian_batch(eta, Q)
    scale = 1.0 if stacked or sigma_pos_mm is None else float(sigma_pos_mm)
    J = np.asarray(J, float) / scale
    obs = setup.observations(model, lambda skip: kin)
    Jp = [o.jacobian(kin, eta, Q)[1] for o in obs]
    Js = np.vstack([J, *Jp]) if Jp else J
    s = np.linalg.svd(Js, compute_uv=False)
    d = column_norm_scaling(Js)
    ss = np.linalg.svd(Js * d, compute_uv=False)
    cov = np.linalg.pinv(Js.T @ Js)
    post = model.eta_to_file_units(np.sqrt(np.clip(np.diag(cov), 0.0, None)))
    posterior = dict(zip(model.names, post.tolist()))
    return {
        "rank": numerical_rank(Js, rtol),
        "n": model.n_params,
        "rows": int(Js.shape[0]),
        "n_priors": int(sum(o.n_rows for o in obs)),
        "cond": float(s[0] / s[-1]) if s[-1] > 0 else float("inf"),
        "cond_scaled": float(ss[0] / ss[-1]) if ss[-1] > 0 else float("inf"),
        "posterior": posterior,
        "dominated": prior_dominated(setup.sigmas, posterior),
    }


def posterior_report(info: Mapping[str, Any], setup: PriorSetup) -> list[str]:
    """The lines ``casadical identifiability`` prints for :func:`posterior_identifiability`."""
    full = "full" if info["rank"] == info["n"] else "RANK-DEFICIENT"
    dom = info["dominated"]
    out = [
        "",
        f"with priors ({info['n_priors']} prior rows; data rows in σ units): posterior rank {info['rank']} of "
        f"{info['n']} ({full}); cond (σmax/σmin) {info['cond']:.4g}, column-normalised {info['cond_scaled']:.4g}",
        f"prior-dominated (posterior σ > prior σ/√2): {len(dom)} of {info['n_priors']}"
        + (
            ": " + ", ".join(f"{n} ({info['posterior'][n]:.3g} vs prior {setup.sigmas[n]:g})" for n in dom[:10])
            if dom
            else ""
        ),
    ]
    return out
