"""The problem layer: a calibration problem ready for any solver.

:func:`prepare` checks the data against the model, decides which parameters
are free (user choice, tool rotations without orientation data, parameters
the model itself cannot identify), decides how the measurements are used
(:class:`~casadical.observations.Rows`, the observation objects) and builds
the Functions. :class:`Prepared` is the result: the reduced model, the data,
the decisions as fields, and a ``caches`` dict for what solvers compute once
per problem. Its stacked rows (``residual``, ``jacobian``, ``n_rows``,
``row_labels``, ``row_pose``, ``row_weights``) cover every observation the
fit uses, with one sign convention: e = measured − predicted, J = ∂e/∂η.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Iterator, MutableMapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .conditioning import positive_definite
from .data import Measurements
from .identifiability import NEAR_RTOL, NULL_RTOL, random_near_nominal, structural_rank
from .kinematics import Kinematics
from .limits import DENSE_POSES, RANK_POSES
from .model import RobotModel
from .observations import Observation, Rows, build_rows, decide_orientation, observations_for
from .observations import stack as _stack
from .observations.position import PositionObservation
from .observations.setup import Setup
from .result import Status

__all__ = [
    "Options",
    "Prepared",
    "prepare",
    "prepare_setups",
    "check_options",
    "check_measurements",
    "length_scale",
    "model_unidentifiable",
    "random_configurations",
    "orientation_only",
    "underdetermined_message",
    "StatisticalStop",
    "min_relative_sv",
    "DENSE_POSES",
    "RANK_POSES",
    "RANK_RTOL",
    "CHI2_TOL",
    "CHI2_ITERS",
    "CHI2_REMAINING",
    "NEAR_RTOL",
]

#: relative singular-value tolerance (of the column-normalised J) for rank decisions: the same as
#: ``casadical identifiability`` (one definition, :func:`casadical.identifiability.numerical_rank`)
RANK_RTOL = NULL_RTOL
#: statistical convergence: accepted steps that lower χ² (cost in units of σ̂²/2, σ̂² = 2·cost/dof) by less
#: than this, CHI2_ITERS times in a row, no longer change the fit (10³ more iterations to gain one unit)
CHI2_TOL = 1e-3
CHI2_ITERS = 3
#: ... while the decrease the Gauss–Newton model still predicts is below this many χ² units (0.1 standard error)
CHI2_REMAINING = 1e-2


def _relative_sv_below(JtJ: np.ndarray, rtol: float) -> float:
    """:func:`min_relative_sv` if it may be below ``rtol``; else 1 (clearly above: no eigenvalues computed).

    With the column-normalised JᵀJ = A (unit diagonal, so λmax ≤ n), a Cholesky factorisation of
    A − n·rtol²·I proves λmin > n·rtol²·I ≥ rtol²·λmax (its rounding, ~n·ε, is far below n·rtol²); it is
    that of JᵀJ − n·rtol²·diag(JᵀJ), the same matrix scaled by D^½ on both sides (no division).
    """
    n = JtJ.shape[0]
    d = JtJ.diagonal()
    if n and rtol * rtol > 1e3 * np.finfo(float).eps and min(d.tolist()) > 0:  # (a list: numpy's all() is slow)
        B = JtJ.copy()
        B.flat[:: n + 1] -= (n * rtol * rtol) * d
        if positive_definite(B):
            return 1.0
    return min_relative_sv(JtJ)


def min_relative_sv(JtJ: np.ndarray) -> float:
    """Smallest singular value of the column-normalised J relative to its largest, from JᵀJ."""
    d = np.sqrt(np.maximum(np.diag(JtJ), 1e-300))
    ev = np.linalg.eigvalsh(JtJ / np.outer(d, d))
    return float(np.sqrt(max(ev[0], 0.0) / ev[-1])) if ev.size and ev[-1] > 0 else 0.0


class StatisticalStop:
    """Stops an LM iteration that only crawls along nearly unidentifiable directions.

    After each accepted step with cost decrease ``dc``: when χ² fell by less
    than :data:`CHI2_TOL` for :data:`CHI2_ITERS` steps in a row and the
    column-normalised J has a relative singular value below
    :data:`NEAR_RTOL` (or ``always`` and the first-order optimality ``opt``
    is within ``otol``, as for the other step and cost tests), and the
    decrease the Gauss–Newton model still predicts, opt²·dof χ² units, is
    below :data:`CHI2_REMAINING`, the fit no longer changes
    and the remaining motion is along directions the data does not determine.
    """

    def __init__(self, dof: int, always: bool = False, otol: float = 1e-4):
        self.dof, self.always, self.otol, self.count = max(int(dof), 1), always, otol, 0

    def __call__(self, dc: float, cost: float, JtJ_fn, opt: float, proven=None) -> tuple[str, str] | None:
        """After an accepted step: the stop, or None. ``proven``, if given, is a callable that may prove
        cheaply that no relative singular value is below :data:`NEAR_RTOL` (the fused kernel's proof)."""
        dchi2 = dc * self.dof / max(cost, 1e-300)
        self.count = self.count + 1 if 0 <= dchi2 <= CHI2_TOL else 0
        # and the Gauss–Newton model's remaining decrease (opt²·cost, in χ² units opt²·dof) is insignificant:
        # never at a point that is not nearly stationary
        if self.count < CHI2_ITERS or not opt * opt * self.dof <= CHI2_REMAINING:
            return None
        rel = 1.0 if proven is not None and proven() else _relative_sv_below(JtJ_fn(), NEAR_RTOL)
        # without a nearly unidentifiable direction the Gauss–Newton prediction is reliable: opt ≤ otol as well
        if not (rel < NEAR_RTOL or (self.always and opt <= self.otol)):
            return None
        why = (
            f"nearly unidentifiable direction(s): relative singular value {rel:.1e} < {NEAR_RTOL:g}"
            if rel < NEAR_RTOL
            else "after the damped fallback"
        )
        return Status.CONVERGED_COST, (
            f"the fit no longer changes: χ² fell by less than {CHI2_TOL:g} per "
            f"iteration for {CHI2_ITERS} iterations and the predicted further "
            f"decrease is {opt * opt * self.dof:.1e} < {CHI2_REMAINING:g} ({why})"
        )


@dataclass
class Options:
    """Stopping and safety settings common to all solvers.

    Every stopping threshold sits at least 100× above the rounding level of
    its quantity, and none mixes units, so that a run stops at the same
    iteration on every machine and a huge start value cannot fake convergence.
    A run is reported as converged only when first-order optimality holds
    (``gtol``), or the residual is at rounding level (exact data).

    Attributes
    ----------
    max_iter : int
        Iteration limit.
    xtol : float
        Step test ‖Δx ⊘ s‖ ≤ xtol with s = 1 rad for rotations and the data's
        length scale L (RMS distance of the measured points from the origin)
        for translations: unit-consistent and independent of ‖x‖.
    ftol : float
        Relative cost decrease of an accepted step ≤ ftol.
    gtol : float
        First-order optimality ‖P_J e‖ / ‖e‖ ≤ gtol stops as converged: the
        cosine between the residual and the Jacobian's range (independent of
        any column scaling; the remaining Gauss–Newton step is about
        gtol·√dof standard errors, and would lower the cost by a fraction gtol²).
    otol : float
        A step or cost test counts as convergence only if the optimality is
        ≤ otol too (or the residual is at rounding level); a tiny step
        without it is reported as a stall, never as success.
    blowup : float
        Declare divergence when cost > blowup·max(cost₀, 1).
    fix_unidentifiable : bool
        Fix parameters unidentifiable for the model itself (rank at random
        joint configurations) at nominal (with a warning); if False they stay
        free and the minimum-norm step is used.
    """

    max_iter: int = 100
    xtol: float = 1e-9
    ftol: float = 1e-12
    gtol: float = 1e-8
    otol: float = 1e-4
    blowup: float = 1e8
    fix_unidentifiable: bool = True

    def __post_init__(self) -> None:
        check_options(self)


def check_options(o: Options) -> None:
    """Refuse option values that cannot mean anything (NaN, negative, a zero iteration limit...)."""
    if isinstance(o.max_iter, bool) or not isinstance(o.max_iter, (int, np.integer)) or o.max_iter < 1:
        raise ValueError(f"max_iter must be a whole number ≥ 1, got {o.max_iter!r}")
    for name in ("xtol", "ftol", "gtol", "otol"):
        v = getattr(o, name)
        if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v) or not 0 <= v < 1:
            raise ValueError(f"{name} must be a finite number in [0, 1), got {v!r}")
    if not isinstance(o.blowup, (int, float, np.floating)) or not o.blowup > 0 or not math.isfinite(o.blowup):
        raise ValueError(f"blowup must be a finite number > 0, got {o.blowup!r}")


#: decisions of :func:`prepare` that live in ``Prepared`` fields (``prep.extra[key]`` is an alias of them)
_DECISIONS = (
    "orientation",
    "orientation_params",
    "joint_orientation_params",
    "rank_index",
    "length_scale",
    "pose_labels",
    "fixed_user",
    "underdetermined",
)


class _ExtraView(MutableMapping):
    """``Prepared.extra`` as it was: one dict of decisions and caches. Decision keys read and write the
    fields of :class:`Prepared` (None = absent), every other key is ``Prepared.caches``."""

    def __init__(self, prep: Prepared) -> None:
        self._prep = prep

    def __getitem__(self, key: str) -> Any:
        if key in _DECISIONS:
            v = getattr(self._prep, key)
            if v is None:
                raise KeyError(key)
            return v
        return self._prep.caches[key]

    def __setitem__(self, key: str, value: Any) -> None:
        if key in _DECISIONS:
            setattr(self._prep, key, value)
        else:
            self._prep.caches[key] = value

    def __delitem__(self, key: str) -> None:
        if key in _DECISIONS:
            setattr(self._prep, key, None)
        else:
            del self._prep.caches[key]

    def __iter__(self) -> Iterator[str]:
        yield from (k for k in _DECISIONS if getattr(self._prep, k) is not None)
        yield from self._prep.caches

    def __len__(self) -> int:
        return sum(1 for _ in self)


@dataclass
class Prepared:
    """A problem ready for a solver: the reduced (free-parameter) model, its data and observations.

    ``free_model`` has every fixed parameter turned into a known constant, so
    solvers see only free parameters; :meth:`full_eta` maps back. The
    decisions of :func:`prepare` are fields (``orientation`` … ``underdetermined``);
    ``caches`` holds what solvers compute once per problem (shared by the
    shallow copies ``dataclasses.replace`` makes). ``extra`` is the old
    mapping of both, kept as an alias view.
    """

    model: RobotModel
    free_model: RobotModel
    kin: Kinematics
    Q: np.ndarray  # (M, n) internal units
    P: np.ndarray  # (M, 3) mm
    y: np.ndarray  # stacked measured positions, a view of P
    free: np.ndarray  # bool mask over the model's parameters
    fixed: list[str]
    messages: list[str]
    eta0_full: np.ndarray
    Tm: np.ndarray | None = None  # (M, 4, 4) measured poses if orientation data is used
    singular_start: bool = False
    setup_s: float = 0.0
    rows: Rows | None = None  # weights and orientation rows (observations.Rows); None = plain positions
    #: 'joint' | 'separate' | 'none': how orientation data is used
    orientation: str = "none"
    #: tool rotations identified in a separate orientation step (separate mode)
    orientation_params: list[str] = field(default_factory=list)
    #: tool rotations free in every solver (joint mode), else None
    joint_orientation_params: list[str] | None = None
    #: poses used for rank decisions (a fixed subsample of many poses)
    rank_index: np.ndarray | None = None
    #: RMS distance of the measured points from the origin, mm (≥ 1)
    length_scale: float | None = None
    pose_labels: np.ndarray | None = None
    #: the parameters the user fixed
    fixed_user: list[str] = field(default_factory=list)
    #: (status detail, message) when the poses cannot determine the free parameters, else None
    underdetermined: tuple[str, str] | None = None
    #: measurement setups beyond the main positions/poses (observations.setup.Setup: targets, sockets,
    #: planes, priors); their rows follow the main observation's
    setups: list = field(default_factory=list)
    caches: dict = field(default_factory=dict)

    @property
    def extra(self) -> MutableMapping:
        """Decisions and caches in one mapping (``Prepared.extra`` from before the problem layer; an alias view)."""
        return _ExtraView(self)

    @property
    def M(self) -> int:
        return self.Q.shape[0]

    @property
    def eta0(self) -> np.ndarray:
        return self.eta0_full[self.free]

    def full_eta(self, eta_free: np.ndarray) -> np.ndarray:
        out = self.eta0_full.copy()
        out[self.free] = eta_free
        return out

    # -- the stacked rows of all observations ---------------------------------------
    @property
    def observations(self) -> list[Observation]:
        """The observation objects the fit uses (from :attr:`rows`: positions, or full poses in joint mode)."""
        rows = self.rows
        key: tuple[Any, ...] = (rows, self.P) + ((rows.sp, rows.sr, rows.Rm, rows.robust) if rows is not None else ())
        key = key + (self.free_model,)
        hit = self.caches.get("observations")
        if hit is not None and len(hit[0]) == len(key) and all(a is b for a, b in zip(hit[0], key)):
            return hit[1]
        obs = observations_for(self.P, rows) if self.M else []
        for s in self.setups:
            obs += s.observations(self.free_model, self.kinematics)
        self.caches["observations"] = (key, obs)
        return obs

    def kinematics(self, skip: frozenset[str] = frozenset()) -> Kinematics:
        """The (cached) Kinematics of the free model with the element groups ``skip`` off the chain."""
        return _kinematics(self.free_model, frozenset(skip))

    @property
    def n_rows(self) -> int:
        """Total number of stacked residual rows over all observations."""
        return sum(o.n_rows for o in self.observations)

    @property
    def row_labels(self) -> np.ndarray:
        """Label of each stacked row (``x``, ``y``, ``z``, ``rx``, ``ry``, ``rz``, ...)."""
        return _stack.stacked_labels(self.observations)

    @property
    def row_pose(self) -> np.ndarray:
        """Pose index (0-based) of each stacked row; −1 for a row that belongs to no pose."""
        return _stack.stacked_pose(self.observations)

    @property
    def row_weights(self) -> np.ndarray | None:
        """Weight (1/σ · robust factor) of each stacked row, or None when all are 1."""
        return _stack.stacked_weights(self.observations)

    @property
    def plain(self) -> bool:
        """Unit-weight position rows only (no σ, robust weights or orientation rows)."""
        rows = self.rows
        if self.setups:
            return False
        return rows is None or (rows.sp is None and rows.robust is None and not rows.joint)

    def residual(self, eta_free: np.ndarray) -> np.ndarray:
        """Stacked weighted residual e = W (measured − predicted) over all observations (y − p for plain positions, mm)."""
        if self.plain:  # the common small solve: no observation objects on the way (same numbers)
            return self.y - self.kin.positions(eta_free, self.Q).ravel()
        return _stack.stacked_residual(self.observations, self.kin, eta_free, self.Q)

    def cost(self, eta_free: np.ndarray) -> float:
        """½‖e‖² of the (weighted, stacked) residual: mm² for plain position rows."""
        e = self.residual(eta_free)
        return 0.5 * float(e @ e)

    def jacobian(self, eta_free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(e, ∂e/∂η) at eta_free: the stacked weighted residual (measured − predicted) and its
        Jacobian over the free parameters (= −∂p/∂η for position rows)."""
        if self.plain:
            p, J = self.kin.jacobian_batch(eta_free, self.Q)
            return self.y - p, -J
        return _stack.stacked_jacobian(self.observations, self.kin, eta_free, self.Q)


_KIN_CACHE: dict[int, tuple[RobotModel, Kinematics]] = {}


def _kinematics(model: RobotModel, skip: frozenset[str] = frozenset()) -> Kinematics:
    """Kinematics for a model (the element groups ``skip`` off the chain), cached by its structure and
    known values.

    Identified values are inputs of the Functions, so models that differ only
    in them (different start guesses) share one Kinematics. A model with several tool blocks and no
    ``skip`` gives the chain to the first tool block: the fit's main data is target 1.
    """
    if not skip and len(model.tool_groups) > 1:
        skip = frozenset(model.tool_groups[1:])
    groups = tuple(e.group for e in model.elements) if (skip or model.setup_elements) else ()
    key = hash(
        (
            model.flags,
            tuple((e.kind, e.mode, e.status, e.axis, 0.0 if e.is_identified else e.value) for e in model.elements),
            groups,
            tuple(sorted(skip)),
        )
    )
    hit = _KIN_CACHE.get(key)
    if hit is None:
        if len(_KIN_CACHE) > 64:
            _KIN_CACHE.clear()
        hit = (model, Kinematics(model, skip))
        _KIN_CACHE[key] = hit
    return hit[1]


def orientation_only(model: RobotModel) -> list[str]:
    """Identified rotations after the chain's last translation: positions do not
    depend on them, only orientation data can identify them (sec. 2.3.2, 4.3)."""
    last_t = max((i for i, e in enumerate(model.elements) if e.kind == "T"), default=-1)
    return [
        e.name
        for i, e in enumerate(model.elements)
        if i > last_t and e.kind == "R" and e.is_identified and not e.is_active
    ]


def random_configurations(model: RobotModel, Q: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` random joint configurations within the joints' ranges (internal units).

    Revolute joints: uniform in their limits when the model has them
    (``model.joint_limits``, e.g. from a URDF), else in [−π, π]. Prismatic
    joints: their limits, else the span of the given ``Q`` widened by 100 mm.
    """
    rng = np.random.default_rng(seed)
    limits = getattr(model, "joint_limits", None)
    limits = [None] * model.n_joints if limits is None else limits
    out = np.empty((n, model.n_joints))
    for j, e in enumerate(model.joints):
        lim = limits[j] if j < len(limits) else None
        if lim is not None and np.all(np.isfinite(lim)) and lim[1] > lim[0]:
            lo, hi = float(lim[0]), float(lim[1])
        elif e.kind == "R":
            lo, hi = -np.pi, np.pi
        else:
            lo, hi = (float(Q[:, j].min()) - 100.0, float(Q[:, j].max()) + 100.0) if len(Q) else (-100.0, 100.0)
        out[:, j] = rng.uniform(lo, hi, n)
    return out


def _plausible(model: RobotModel, eta: np.ndarray, L: float) -> np.ndarray:
    """``eta`` with rotations wrapped to (−π, π] and translations clipped to ±10 L: a start value of 10¹⁵
    (a typo, or a unit mix-up) must not make the model look unidentifiable."""
    out = np.array(eta, float)
    r, t = model.rot_index, model.trans_index
    out[r] = np.angle(np.exp(1j * out[r]))
    out[t] = np.clip(out[t], -10 * L, 10 * L)
    return out


def model_unidentifiable(
    model: RobotModel, Q: np.ndarray, known: set[str], seed: int = 0, P: np.ndarray | None = None
) -> list[str]:
    """Parameters unidentifiable for the *model itself*: rank at random in-range configurations.

    J is evaluated at random joint configurations (at least 2N/3 + 20 of
    them) and random parameters near the model's values (made plausible:
    angles wrapped, translations within ±10 times the data's length scale
    ``P``); parameters along
    its null directions (one distinct parameter per direction, see
    :func:`casadical.identifiability.dependent_parameters`) are returned.
    The user's poses play no part: a deficiency of theirs is reported as
    underdetermined data, never fixed silently.
    """
    from .identifiability import dependent_parameters, random_near_nominal

    L = length_scale(None if P is None else P)
    out: list[str] = []
    for _ in range(3):  # fixing can (rarely) expose a further direction
        known_now = known | set(out)
        sub = model.with_known([n for n in model.names if n in known_now]) if known_now else model
        if sub.n_params == 0:
            break
        # twice as many position rows as parameters, and a margin
        k = PositionObservation.rows_per_pose()
        Qr = random_configurations(model, Q, max(2 * sub.n_params // k + 20, 30), seed)
        eta = random_near_nominal(sub, _plausible(sub, sub.eta_nominal, L), seed)
        _, J = _kinematics(sub).jacobian_batch(eta, Qr)
        dep = dependent_parameters(J, sub.names, RANK_RTOL)
        if not dep:
            break
        out += dep
    return out


def _orientation_split(model: RobotModel, meas: Measurements, fixed: list[str], use_orientation: bool):
    """Tool rotations: identified from orientation data (``use_orientation``), or fixed (sec. 2.3.2)."""
    orient = [n for n in orientation_only(model) if n not in fixed]
    msgs = []
    if orient and not use_orientation:
        why = (
            "the model's first line says no orientation data"
            if not model.has_orientation
            else "the data has no r11..r33 columns"
            if meas.R is None
            else "orientation data not used"
        )
        msgs.append(
            f"tool rotations {orient} cannot be identified from positions ({why}); kept at nominal (sec. 2.3.2)"
        )
        fixed = fixed + orient
        orient = []
    return fixed, orient, use_orientation, msgs


def _fixed_names(model: RobotModel, fixed: list[str] | None) -> list[str]:
    """The parameters to fix, old (v1) names resolved; a clear error for a name the model does not have."""
    fixed = list(dict.fromkeys(model.resolve_names(fixed or [])))
    unknown = set(fixed) - set(model.names)
    if unknown:
        raise ValueError(f"cannot fix {sorted(unknown)}: not parameters of {model.source}")
    return fixed


def _rank_decisions(
    model: RobotModel,
    free_model: RobotModel,
    kin: Kinematics,
    meas: Measurements,
    Q: np.ndarray,
    fixed: list[str],
    decided: dict[str, Any],
    msgs: list[str],
) -> bool:
    """The start's rank: ``decided['underdetermined']`` when the poses cannot determine the free
    parameters, a note in ``msgs`` for a singular start; returns whether the start is singular."""
    if not free_model.n_params:
        decided["underdetermined"] = (
            "no free parameters",
            f"{model.source}: no parameter is left to identify (fixed: {fixed}); mark parameters 'i' in the model file",
        )
        return False
    idx = decided["rank_index"]
    eta_r = _plausible(free_model, free_model.eta_nominal, decided["length_scale"])
    sr = structural_rank(kin, free_model, Q[idx], eta=eta_r, rtol=RANK_RTOL)
    singular_start = bool(sr.singular_at_eta)
    under = underdetermined_message(free_model, meas, sr)
    if under:
        decided["underdetermined"] = under
    elif singular_start:
        msgs.append(
            f"singular start: J is rank-deficient at the start point ({sr.rank - sr.rank_at_eta} "
            f"null direction(s): {'; '.join(d.text for d in sr.directions_at_eta)}) but has full "
            "rank at random points near it, so the deficiency is the start's, not the model's (e.g. "
            "the nominal tool point on the last joint axis); the first step is minimum-norm/damped"
        )
    return singular_start


def prepare(
    model: RobotModel,
    meas: Measurements,
    opts: Options,
    use_orientation: bool | None = None,
    fixed: list[str] | None = None,
    orientation: str | None = None,
    sigma_pos: float | None = None,
    sigma_rot: float | None = None,
    setups: Sequence[Setup] = (),
) -> Prepared:
    """Check data against the model, decide which parameters are free, build the Functions.

    The position solvers see ``free_model``: every parameter not free for the
    position solve is a known constant there. Tool rotations (orientation-only
    parameters) are never part of it; with orientation data they are listed
    in ``orientation_params`` and identified in a separate small
    standard step (sec. 4.3), without it they stay at nominal (sec. 2.3.2).
    Parameters unidentifiable for the model itself (rank at random in-range
    joint configurations, :func:`model_unidentifiable`) are fixed at nominal
    with a warning unless ``opts.fix_unidentifiable`` is False. If the
    user's poses then leave the free parameters rank-deficient, or give no
    degrees of freedom, ``underdetermined`` says so and every
    solver returns ``success=False`` with status ``underdetermined: …``.

    ``orientation`` ('joint' | 'separate' | 'none'; default joint when the
    model's first line marks orientation as measured and the data has
    r11..r33, else none; ``use_orientation=False`` means none) and the
    standard deviations ``sigma_pos`` (mm) / ``sigma_rot`` (deg) — or the
    data's sigma columns — define ``prep.rows`` (:mod:`.rows`). In joint
    mode the tool rotations are free parameters of every solver. ``setups``: :func:`prepare_setups`.
    """
    if setups:  # several targets, sockets, planes, priors
        return prepare_setups(model, meas, opts, setups, fixed, orientation, sigma_pos, sigma_rot)
    return _prepare(model, meas, opts, use_orientation, fixed, orientation, sigma_pos, sigma_rot)


def _prepare(model, meas, opts, use_orientation, fixed, orientation, sigma_pos, sigma_rot) -> Prepared:
    """:func:`prepare` without setups."""
    t0 = time.perf_counter()
    check_measurements(meas, model)
    msgs: list[str] = []
    fixed = _fixed_names(model, fixed)
    fixed_user = list(fixed)
    mode = decide_orientation(model, meas, "none" if use_orientation is False else orientation)
    fixed, orient, use_orientation, m = _orientation_split(model, meas, fixed, mode != "none")
    msgs += m
    Q = meas.q_internal(model)
    not_pos = set(fixed) | set(orient)
    dep = model_unidentifiable(model, Q, not_pos, P=meas.p)
    if dep:
        if opts.fix_unidentifiable:
            fixed += dep
            not_pos |= set(dep)
            msg = (
                f"unidentifiable for this model at any poses: {dep}; fixed at nominal "
                f"(rank at random joint configurations, tolerance {RANK_RTOL:g} of the column-normalised J)"
            )
            warnings.warn(msg, stacklevel=3)
        else:
            msg = f"unidentifiable parameters {dep} left free (minimum-norm steps)"
        msgs.append(msg)
    free = np.array([n not in not_pos for n in model.names])
    free_model = model.with_known([n for n in model.names if n in not_pos]) if not_pos else model
    kin = _kinematics(free_model)
    # rank decisions need only a few hundred poses: use a fixed subsample for large M
    idx = (
        np.arange(len(Q))
        if len(Q) <= RANK_POSES
        else np.sort(np.random.default_rng(0).choice(len(Q), RANK_POSES, replace=False))
    )
    decided: dict[str, Any] = {
        "orientation_params": orient,
        "rank_index": idx,
        "length_scale": length_scale(meas.p),
        "pose_labels": meas.pose,
    }
    singular_start = _rank_decisions(model, free_model, kin, meas, Q, fixed, decided, msgs)
    Tm = meas.T if use_orientation else None
    rows = build_rows(meas, mode, sigma_pos, sigma_rot)
    decided.update({"orientation": mode, "fixed_user": fixed_user})
    if mode == "joint" and orient:  # tool rotations join every solver's parameters (orientation rows see them)
        free = free | np.isin(model.names, orient)
        free_model = model.with_known([n for n, f in zip(model.names, free) if not f])
        kin = _kinematics(free_model)
        decided.update({"orientation_params": [], "joint_orientation_params": orient})
    if rows.sigma_note:
        msgs.append(rows.sigma_note)
    # P and y are views of the measured positions (one copy of the data; no solver writes to them)
    P = np.ascontiguousarray(meas.p, dtype=float)
    return Prepared(
        model,
        free_model,
        kin,
        Q,
        P,
        P.reshape(-1),
        free,
        fixed,
        msgs,
        model.eta_nominal,
        Tm,
        singular_start,
        time.perf_counter() - t0,
        rows=rows,
        **decided,
    )


def _setup_length_scale(prep: Prepared) -> float:
    """The data's length scale without measured points: RMS of the nominal tool points at the setup's poses."""
    obs = [o for o in prep.observations if o.Q is not None]
    if prep.M:
        return length_scale(prep.P)
    if not obs:
        return 1.0
    Q = np.vstack([o.Q for o in obs if o.Q is not None])[:RANK_POSES]
    return length_scale(
        prep.kinematics(frozenset(prep.model.tool_groups[1:])).positions(prep.free_model.eta_nominal, Q)
    )


def _setup_dependent(prep: Prepared, seed: int = 0) -> list[str]:
    """Parameters along null directions of the stacked rows at a random point near the start."""
    from .identifiability import dependent_parameters

    fm = prep.free_model
    eta = random_near_nominal(fm, _plausible(fm, fm.eta_nominal, prep.length_scale or 1.0), seed)
    _, J = prep.jacobian(eta)
    return dependent_parameters(J, fm.names, RANK_RTOL)


def prepare_setups(
    model: RobotModel,
    meas: Measurements,
    opts: Options,
    setups: Sequence[Setup],
    fixed: list[str] | None = None,
    orientation: str | None = None,
    sigma_pos: float | None = None,
    sigma_rot: float | None = None,
) -> Prepared:
    """:func:`prepare` with measurement setups (several targets, sockets, planes, priors).

    The setups' own parameters join the model (groups ``setup.*``); ``meas``
    may have no measured points (``p`` None: e.g. sockets only). Which
    parameters are free is decided on the stacked rows of every observation
    at a random point near the start, at the data's configurations: the
    parameters along their null directions (e.g. the base transform and the
    scale with sockets and no distance) are fixed at nominal with a message
    naming them (or, with ``opts.fix_unidentifiable`` False, left free).
    Orientation rows: ``joint`` or ``none`` (no separate step).
    """
    t0 = time.perf_counter()
    els = [e for s in setups for e in s.elements(model)]
    model = model.with_setup(els) if els else model
    has_main = meas.p is not None and meas.M > 0
    if has_main:
        check_measurements(meas, model)
    else:
        meas.check_model(model)
    fixed = _fixed_names(model, fixed)
    fixed_user = list(fixed)
    from .identifiability import setup_gauge  # no measured point: the base transform (and scale) are not seen

    gauge = setup_gauge(model, setups, has_main, fixed)
    fixed = fixed + (gauge[0] if gauge else [])
    mode = decide_orientation(model, meas, orientation) if has_main else "none"
    if mode == "separate":
        raise ValueError("--orientation separate is not available with measurement setups: use joint or none")
    Q = meas.q_internal(model) if has_main else np.zeros((0, model.n_joints))
    P = np.ascontiguousarray(meas.p, dtype=float) if has_main else np.zeros((0, 3))
    rows = build_rows(meas, mode, sigma_pos, sigma_rot) if has_main else None

    def build(fixed_now: list[str]) -> Prepared:
        free = np.array([n not in fixed_now for n in model.names])
        fm = model.with_known(fixed_now) if fixed_now else model
        prep = Prepared(
            model, fm, _kinematics(fm, frozenset(model.tool_groups[1:])), Q, P, P.reshape(-1), free,
            list(fixed_now), [], model.eta_nominal, meas.T if mode == "joint" else None, rows=rows,
            orientation=mode, fixed_user=fixed_user, pose_labels=meas.pose, rank_index=np.arange(len(Q)),
            setups=list(setups),
        )  # fmt: skip
        prep.length_scale = _setup_length_scale(prep)
        return prep

    prep, msgs = build(fixed), ([gauge[1]] if gauge else [])
    for _ in range(3):  # fixing can (rarely) expose a further direction
        if not prep.free_model.n_params:
            break
        dep = _setup_dependent(prep)
        if not dep or not opts.fix_unidentifiable:
            if dep:
                msgs.append(f"parameters {dep} are not determined by these rows; left free (minimum-norm steps)")
            break
        msgs.append(
            f"not determined by these measurements ({'; '.join(s.describe() for s in setups)}): {dep}; "
            f"fixed at nominal (rank of the stacked rows near the start, tolerance {RANK_RTOL:g})"
        )
        warnings.warn(msgs[-1], stacklevel=3)
        prep = build(prep.fixed + dep)
    prep.messages = msgs + ([rows.sigma_note] if rows is not None and rows.sigma_note else [])
    n_free, n_rows = prep.free_model.n_params, prep.n_rows
    if n_free == 0:
        prep.underdetermined = ("no free parameters", f"{model.source}: no parameter is left to identify")
    elif n_rows <= n_free:
        prep.underdetermined = (
            f"{n_rows} rows for {n_free} free parameters (dof {n_rows - n_free})",
            f"{meas.source}: underdetermined: {n_rows} rows for {n_free} free parameters. Measure more poses. "
            "Nothing was solved.",
        )
    prep.setup_s = time.perf_counter() - t0
    return prep


def check_measurements(meas: Measurements, model: RobotModel) -> None:
    """Calibration data must match the model and hold finite positions."""
    if not isinstance(model, RobotModel):
        raise TypeError(f"model must be a RobotModel (casadical.load_model(path)), got {type(model).__name__}")
    if not isinstance(meas, Measurements):
        hint = (
            (" (a DataFrame: write it to CSV and use casadical.load_measurements, or build Measurements(q_deg, p_mm))")
            if type(meas).__name__ == "DataFrame"
            else ""
        )
        raise TypeError(f"meas must be casadical.Measurements, got {type(meas).__name__}{hint}")
    meas.check_model(model)
    if meas.p is None:
        raise ValueError(f"{meas.source}: calibration data needs measured positions x, y, z")
    if model.n_params == 0:
        raise ValueError(
            f"{model.source}: the model has no identified parameters (no 'i' T matrices); "
            "mark the parameters to calibrate with 'i', e.g. 't,c,i,x'"
        )
    if meas.M == 0:
        raise ValueError(f"{meas.source}: no poses")


def length_scale(P: np.ndarray | None) -> float:
    """Characteristic length (mm) of the data: RMS distance of the measured points from the origin, ≥ 1 mm."""
    if P is None or len(P) == 0:
        return 1.0
    return max(1.0, float(np.sqrt(np.mean(np.sum(np.asarray(P, float) ** 2, axis=1)))))


def underdetermined_message(
    fm: RobotModel, meas: Measurements, sr, rows_per_pose: int | None = None
) -> tuple[str, str] | None:
    """(status detail, message) when the poses cannot determine the free parameters, else None.

    ``sr`` is the structural rank of the rows of ``rows_per_pose`` rows per
    pose it was computed from (default: the position observation's).
    """
    from .identifiability import dependent_parameters

    k = PositionObservation.rows_per_pose() if rows_per_pose is None else int(rows_per_pose)
    n_free, M = fm.n_params, meas.M
    rows = k * M
    rank = sr.rank  # best rank at the start and random points near it: a property of the poses
    if rank >= n_free and rows > n_free:
        return None
    more_rank = -(-(n_free - rank) // k) if rank < n_free else 0
    more_dof = (n_free - rows) // k + 1 if rows <= n_free else 0
    more = max(more_rank, more_dof, 1)
    if rows <= n_free:
        detail = f"{M} pose{'' if M == 1 else 's'} give{'s' if M == 1 else ''} {rows} equations for {n_free} free parameters (dof {rows - n_free})"
    else:
        detail = f"the {M} poses give rank {rank} for {n_free} free parameters"
    fix = ""
    if rank < n_free:
        dirs = sr.directions_structural or sr.directions_at_eta
        names = [d.terms[0][0] for d in dirs][: n_free - rank]
        try:
            _, J = _kinematics(fm).jacobian_batch(fm.eta_nominal, meas.q_internal(fm)[:RANK_POSES])
            names = dependent_parameters(J, fm.names, RANK_RTOL) or names
        except Exception:  # pragma: no cover - the names above are the fallback
            pass
        shown = ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "")
        fix = f", or fix {len(names)} parameter(s) ({shown})"
    msg = (
        f"{meas.source}: underdetermined: {detail}. Measure at least {more} more pose(s) at distinct joint "
        f"configurations spread over the joint ranges{fix}. Nothing was solved."
    )
    return detail, msg
