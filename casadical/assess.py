"""Can a calibration be trusted? Warnings about the result and hints about the data's units.

:func:`quality_warnings` looks at a finished calibration: a fit that cannot
be right (RMS error above 1 % of the workspace scale, or link geometry moved
by more than 10 % of it), gross errors, χ²/dof > 2 with σ given (all from
:func:`casadical.solvers.rows.fit_statistics`), too few equations per
parameter, parameters whose change is below their standard error (with no
advice to fix them: not significant is not a reason to fix), and a
validation error far above the calibration error. :func:`unit_hints`
looks at the data before solving: positions in metres or inches, joint
angles in radians. Both return plain sentences; the command line prints
them on lines starting ``warning:`` and keeps them in ``summary.csv``.
"""

from __future__ import annotations

import math

import numpy as np

from .data import Measurements
from .model import RobotModel

__all__ = ["quality_warnings", "unit_hints", "MIN_REDUNDANCY", "VALIDATION_RATIO"]

#: equations per free parameter below which a warning is given
MIN_REDUNDANCY = 2.0
#: a validation mean above this many calibration RMS is suspicious (over-fitting, or a changed robot)
VALIDATION_RATIO = 3.0


def quality_warnings(
    res,
    model: RobotModel,
    std_errors: np.ndarray | None = None,
    cal_errors: np.ndarray | None = None,
    val_errors: np.ndarray | None = None,
) -> list[str]:
    """Warnings about a converged calibration (empty if nothing is suspicious).

    Parameters
    ----------
    res : CalibrationResult
    model : RobotModel
    std_errors : ndarray (N,), optional
        Standard errors in file units (deg, mm), NaN where not identified.
    cal_errors, val_errors : ndarray, optional
        Per-pose position error norms ‖e‖ (mm) on the calibration and
        validation sets; "calibration RMS" and "validation mean" are their
        statistics.
    """
    out: list[str] = list(res.extra.get("fit_warnings", [])) if res.success else []
    red = getattr(res, "redundancy", float("nan"))
    if math.isfinite(red) and red < MIN_REDUNDANCY:
        out.append(
            f"redundancy {red:.2f} < {MIN_REDUNDANCY:g} equations per free parameter: the estimates "
            "follow the noise; measure more poses (at least twice as many equations as parameters)"
        )
    if std_errors is not None and res.success:
        se = np.asarray(std_errors, float)
        change = model.eta_to_file_units(res.eta) - model.eta_to_file_units(res.eta0)
        bad = [i for i in range(len(se)) if np.isfinite(se[i]) and abs(change[i]) < se[i]]
        if bad:
            unit = {i: model.parameters[i].unit for i in bad}
            worst = max(bad, key=lambda i: se[i] / max(abs(change[i]), 1e-300))
            listed = ", ".join(model.names[i] for i in bad)
            out.append(
                f"{len(bad)} of {int(np.isfinite(se).sum())} parameters not significant "
                f"(|change| < standard error): {listed}; e.g. {model.names[worst]} changed "
                f"{abs(change[worst]):.3g} {unit[worst]} with a standard error of {se[worst]:.3g} "
                f"{unit[worst]}. This is no reason to fix them: a fixed parameter whose true value "
                "differs from nominal biases the others (on the thesis PUMA, fixing the 9 such "
                "parameters raises the validation error from 0.67 to 1.32 mm); to determine them, "
                "measure poses that excite them (casadical design)"
            )
    if cal_errors is not None and val_errors is not None and len(cal_errors) and len(val_errors):
        rms = float(np.sqrt(np.mean(np.square(cal_errors))))
        vmean = float(np.mean(val_errors))
        if vmean > VALIDATION_RATIO * rms:
            out.append(
                f"validation mean {vmean:.3g} mm > {VALIDATION_RATIO:g}× the calibration RMS {rms:.3g} mm: "
                "the calibration does not carry over to new poses (too few or too similar calibration "
                "poses, or the validation data is from another set-up)"
            )
    return out


def _fit_rms(kin, eta: np.ndarray, Q: np.ndarray, P: np.ndarray) -> float:
    with np.errstate(all="ignore"):
        pred = kin.positions(eta, Q)
        return float(np.sqrt(np.mean(np.sum((P - pred) ** 2, axis=1))))


def unit_hints(model: RobotModel, meas: Measurements, kin=None) -> list[str]:
    """Likely unit mix-ups in ``meas`` for ``model`` (files are in degrees and millimetres).

    Positions: the data's extent is compared with the nominal model's reach
    at the same joint values; a factor near 1000 (metres) or 25.4 (inches)
    gives a hint. Joint angles: the spread is compared with the joint
    limits where the model has them (``model.joint_limits``, internal
    units), otherwise a hint is given when every |q| ≤ 2π (a few degrees
    at most, implausible for calibration poses) and the nominal
    model fits better with the values read as radians.
    """
    if meas.p is None or meas.M == 0:
        return []
    from .problem import _kinematics

    kin = kin or _kinematics(model)
    if meas.M > 2000:  # a fixed subsample decides as well, at a fraction of the cost for 10⁶ poses
        meas = meas.subset(np.sort(np.random.default_rng(0).choice(meas.M, 2000, replace=False)))
    eta = model.eta_nominal
    Q = meas.q_internal(model)
    P = meas.p
    assert P is not None  # checked above; subset keeps it
    hints: list[str] = []
    with np.errstate(all="ignore"):
        pred = kin.positions(eta, Q)
    reach = float(np.sqrt(np.mean(np.sum(pred**2, axis=1))))
    extent = float(np.sqrt(np.mean(np.sum(P**2, axis=1))))
    base = _fit_rms(kin, eta, Q, P)
    if reach > 0 and extent > 0:
        ratio = reach / extent
        for factor, unit in ((1000.0, "metres"), (25.4, "inches"), (10.0, "centimetres")):
            if 0.5 * factor < ratio < 2.0 * factor and _fit_rms(kin, eta, Q, P * factor) < 0.5 * base:
                hints.append(
                    f"{meas.source}: the measured positions span {extent:.3g} but the nominal model "
                    f"reaches {reach:.3g} mm at these joint values ({ratio:.0f}× more): x, y, z look "
                    f"like {unit}; the files are in millimetres: multiply them by {factor:g}"
                )
                break
    rev = [j for j, e in enumerate(model.joints) if e.kind == "R"]
    if rev:
        qdeg = meas.q[:, rev]
        limits = getattr(model, "joint_limits", None)
        if limits is not None:
            span = np.radians(np.ptp(qdeg, axis=0))
            lim_span = np.array([limits[j][1] - limits[j][0] if limits[j] is not None else np.nan for j in rev])
            small = np.isfinite(lim_span) & (span < 0.05 * lim_span) & (np.ptp(qdeg, axis=0) > 0)
            suspicious = bool(small.all())
        else:
            suspicious = bool(np.all(np.abs(qdeg) <= 2 * math.pi)) and bool(np.any(np.ptp(qdeg, axis=0) > 0))
        if suspicious:
            Qr = Q.copy()
            Qr[:, rev] = qdeg  # the file's numbers read as radians
            if _fit_rms(kin, eta, Qr, P) < 0.5 * base:
                hints.append(
                    f"{meas.source}: every revolute joint value is within ±2π and the nominal model fits "
                    "far better reading them as radians: q1..qn look like radians; the files are in "
                    "degrees: multiply them by 180/π (57.2958)"
                )
    return hints
