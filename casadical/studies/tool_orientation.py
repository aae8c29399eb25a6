"""Sec. 4.3: the tool's three rotations, identified from orientation data in a separate small standard step.

The new method cannot see the tool rotations (positions do not depend on
them); the thesis proposes to identify them afterwards "with the standard
method", which here is :func:`casadical.solvers.orientation.orientation_step`
(run by ``calibrate`` after any position method when the model's first line
says orientation data exist). Evaluated on synthetic data of a PUMA-560
geometry with three identified tool rotations: the true robot is the
nominal B.3 model with every parameter perturbed (rotations N(0, 0.5°),
translations N(0, 2 mm), tool rotations N(0, 3°), seed 43), measured at
random joints with position noise (uniform ±σ_p per coordinate) and
orientation noise (a rotation about a random axis, N(0, σ_o) per axis).
The full-pose standard method (all parameters on position and orientation
rows at once) is the comparison.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from ..data import Measurements
from ..model import RobotModel, parse_model
from ..problems import problems_dir
from ..synthetic import simulate_measurements
from .claims import Claim
from .common import quiet_calibrate
from .config import Reproduction
from .render import g, md_table

__all__ = [
    "tool_model",
    "tool_orientation_study",
    "appendix_c_study",
    "tool_orientation_claims",
    "render_tool_orientation",
]

#: (position noise half-width mm, orientation noise deg) cases
CASES = ((0.0, 0.0), (0.02, 0.01), (0.2, 0.1))
POSES, SEED = 30, 43
#: (method, calibrate options, description)
METHODS = (
    ("two-step", {"orientation": "separate"}, "two-step + orientation step (sec. 4.3)"),
    ("standard", {"orientation": "joint"}, "standard, full pose"),
)


def tool_model() -> RobotModel:
    """The PUMA 560 B.3 model with orientation data (first line ``a,a,a,a,a,a``) and tool rx, ry, rz identified."""
    text = (problems_dir() / "puma560" / "model.txt").read_text().replace("n,n,n,a,a,a", "a,a,a,a,a,a", 1)
    text = text.rstrip("\n") + "\n! tool rotations (sec. 4.3)\nr,c,i,x\n0\nr,c,i,y\n0\nr,c,i,z\n0\n"
    return parse_model(text, "<puma560 with tool rotations>")


def _true_model(model: RobotModel) -> RobotModel:
    rng = np.random.default_rng(SEED)
    eta = model.eta_nominal.copy()
    tool = set(model.tool_rotation_names)
    for i, name in enumerate(model.names):
        kind = model.parameters[i].kind
        sd = np.radians(3.0) if name in tool else np.radians(0.5) if kind == "R" else 2.0
        eta[i] += sd * rng.standard_normal()
    return model.with_parameters(eta)


def _data(true: RobotModel, noise_mm: float, noise_deg: float, seed: int) -> Measurements:
    meas = simulate_measurements(true, POSES, seed=seed, noise_mm=noise_mm)
    if noise_deg > 0:
        rng = np.random.default_rng(seed + 1)
        dR = Rotation.from_rotvec(np.radians(noise_deg) * rng.standard_normal((POSES, 3))).as_matrix()
        assert meas.R is not None  # simulated data has rotations
        meas.R = np.einsum("mij,mjk->mik", meas.R, dR)
    return meas


def tool_orientation_study(progress: Callable[[str], None] = print) -> pd.DataFrame:
    """One row per noise case × method (``tool_orientation_study.csv``)."""
    model = tool_model()
    true = _true_model(model)
    tool = model.tool_rotation_names
    ti = [model.names.index(n) for n in tool]
    rest = np.setdiff1d(np.arange(model.n_params), ti)
    rows = []
    for k, (nmm, ndeg) in enumerate(CASES):
        meas = _data(true, nmm, ndeg, SEED + 10 * k)
        for method, kw, descr in METHODS:
            progress(f"  tool orientation: ±{nmm:g} mm / {ndeg:g}°, {method}")
            res = quiet_calibrate(model, meas, method, **kw)
            step = res.extra.get("orientation_step", {})
            d = res.eta - true.eta_nominal
            rot = np.degrees(np.abs(d[np.intersect1d(rest, model.rot_index)]))
            rows.append(
                {
                    "data": "synthetic",
                    "noise_pos_mm": nmm,
                    "noise_rot_deg": ndeg,
                    "method": method,
                    "procedure": descr,
                    "converged": bool(res.success),
                    "iterations": int(res.iterations),
                    "orientation_step_iterations": int(step.get("iterations", 0)),
                    "tool_rot_err_deg": float(np.degrees(np.max(np.abs(d[ti])))),
                    "other_rot_err_deg": float(rot.max()),
                    "trans_err_mm": float(np.max(np.abs(d[model.trans_index]))),
                    "tool_rot_true_deg": " ".join(f"{np.degrees(v):.4f}" for v in true.eta_nominal[ti]),
                }
            )
    return pd.DataFrame(rows)


def appendix_c_study(progress: Callable[[str], None] = print) -> pd.DataFrame:
    """The sec. 4.3 step on Lei's appendix C rotations (``tool_orientation_appendix_c.csv``).

    Model ``problems/puma560/model_orientation.txt`` (three identified tool
    rotations after the tool translations; they absorb the ≈100° offset of
    the CMM's tool frame). Rotation error = geodesic angle between predicted
    and measured tool frames, deg; position error as in sec. 5.2.
    """
    from ..data import load_measurements
    from ..kinematics import Kinematics
    from ..model import load_model
    from ..rotations import geodesic_angle

    d = problems_dir() / "puma560"
    model = load_model(d / "model_orientation.txt")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the printed rotations are slightly non-orthonormal
        cal, val = load_measurements(d / "calibration.csv", model), load_measurements(d / "validation.csv", model)
    kin = Kinematics(model)
    rows = []
    for method, kw, descr in METHODS:
        progress(f"  tool orientation: appendix C, {method}")
        res = quiet_calibrate(model, cal, method, **kw)
        step = res.extra.get("orientation_step", {})
        row = {
            "data": "appendix C",
            "method": method,
            "procedure": descr,
            "converged": bool(res.success),
            "iterations": int(res.iterations),
            "orientation_step_iterations": int(step.get("iterations", 0)),
            "tool_rot_deg": " ".join(
                f"{np.degrees(res.eta[model.names.index(n)]):.4f}" for n in model.tool_rotation_names
            ),
        }
        for name, m in (("cal", cal), ("val", val)):
            T = kin.fk_batch(res.eta, m.q_internal(model))
            assert m.R is not None  # simulated data has rotations
            ang = np.degrees(geodesic_angle(T[:, :3, :3], m.R))
            pos = np.linalg.norm(m.p - T[:, :3, 3], axis=1)
            row.update(
                {
                    f"{name}_rot_mean_deg": float(ang.mean()),
                    f"{name}_rot_max_deg": float(ang.max()),
                    f"{name}_pos_mean_mm": float(pos.mean()),
                }
            )
        rows.append(row)
    return pd.DataFrame(rows)


def tool_orientation_claims(rep: Reproduction) -> list[Claim]:
    """Sec. 4.3: tool rotations identified separately by the standard method."""
    df = rep.tables["tool_orientation_study"]
    two = df[df.method == "two-step"].set_index("noise_rot_deg")
    clean = two.loc[0.0]
    noisy = two[two.index > 0]
    full = df[df.method == "standard"].set_index("noise_rot_deg")
    ok = bool(clean.converged) and clean.tool_rot_err_deg < 1e-8
    ac = rep.tables.get("tool_orientation_appendix_c")
    appc = ""
    if ac is not None and len(ac):
        a = ac.set_index("method")
        appc = (
            f"; on Lei's appendix C rotations the separate step gives a validation rotation error of "
            f"{g(a.loc['two-step', 'val_rot_mean_deg'], 3)}° mean (full pose "
            f"{g(a.loc['standard', 'val_rot_mean_deg'], 3)}°) with the position validation error unchanged "
            f"({g(a.loc['two-step', 'val_pos_mean_mm'], 4)} mm)"
        )
    worse = [float(r.tool_rot_err_deg / full.loc[i].tool_rot_err_deg) for i, r in noisy.iterrows()]
    close = ok and max(worse, default=1.0) <= 2.0
    return [
        Claim(
            "tool-orientation-step",
            "4.3",
            "the tool's three rotations can be identified separately by the standard "
            "method from orientation data, with few measurements and without the problems of sec. 3",
            "feasible",
            f"synthetic PUMA geometry, {POSES} poses: noise-free tool-rotation error {g(clean.tool_rot_err_deg, 2)}° in "
            f"{int(clean.orientation_step_iterations)} iterations of the separate step; with noise "
            + ", ".join(
                f"{g(i)}°: {g(r.tool_rot_err_deg, 2)}° (full-pose standard {g(full.loc[i].tool_rot_err_deg, 2)}°)"
                for i, r in noisy.iterrows()
            )
            + appc,
            "agree" if close else "partly",
            "the separate step converges in a few iterations and is exact on exact data"
            + (
                ""
                if close
                else f", but with noise it is {g(min(worse), 2)}–{g(max(worse), 2)}× less accurate than "
                "the full-pose solve: the other rotations stay at their position-only values"
            ),
        )
    ]


def render_tool_orientation(rep: Reproduction) -> list[str]:
    """The tool-orientation section of REPORT.md (lines)."""
    df = rep.tables["tool_orientation_study"]
    return [
        "## Tool orientation after the new method, sec. 4.3 (`tool_orientation_study.csv`)",
        "",
        f"Synthetic data ({POSES} poses) of a PUMA-560 geometry with the three tool rotations identified "
        "(true robot: nominal B.3 model perturbed, tool rotations N(0, 3°)). *two-step* solves the positions "
        "(24 position parameters) and then the tool rotations in a separate Gauss–Newton step on the "
        "orientation rows (sec. 4.3); *standard, full pose* solves all 30 parameters on position and "
        "orientation rows at once.",
        "",
        md_table(
            df,
            [
                "noise_pos_mm",
                "noise_rot_deg",
                "procedure",
                "converged",
                "iterations",
                "orientation_step_iterations",
                "tool_rot_err_deg",
                "other_rot_err_deg",
                "trans_err_mm",
            ],
            [
                "position noise ± (mm)",
                "orientation noise (°)",
                "procedure",
                "converged",
                "iterations",
                "separate-step iterations",
                "max. tool-rotation error (°)",
                "max. other rotation error (°)",
                "max. translation error (mm)",
            ],
        ),
        "",
        "On Lei's appendix C data (`tool_orientation_appendix_c.csv`; model "
        "`problems/puma560/model_orientation.txt`, whose identified tool rotations absorb the ≈100° offset of the "
        "CMM's tool frame; calibrated on the 24 calibration poses, errors on both halves):",
        "",
        md_table(
            rep.tables["tool_orientation_appendix_c"],
            [
                "procedure",
                "converged",
                "iterations",
                "orientation_step_iterations",
                "tool_rot_deg",
                "cal_rot_mean_deg",
                "val_rot_mean_deg",
                "val_rot_max_deg",
                "val_pos_mean_mm",
            ],
            [
                "procedure",
                "converged",
                "iterations",
                "separate-step iterations",
                "tool rx ry rz (°)",
                "cal. rotation error mean (°)",
                "val. rotation error mean (°)",
                "val. max (°)",
                "val. position error mean (mm)",
            ],
        ),
        "",
    ]
