"""``casadical info`` and ``casadical fk``."""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from ..data import load_measurements
from ..kinematics import Kinematics
from ..model import load_model
from ..outputs import atomic_write_csv, preflight

__all__ = ["register", "info_table", "fk_table"]


def info_table(model) -> pd.DataFrame:
    """Parameter table of a model (name, group, role, kind, axis, unit, nominal, line)."""
    rows = model.parameter_table()
    df = pd.DataFrame(rows).rename(columns={"value": "nominal"})
    return df[["name", "group", "role", "kind", "axis", "unit", "nominal", "line"]]


def fk_table(model, meas, eta=None, kin=None) -> pd.DataFrame:
    """Predicted tool positions (mm) and their errors to the measured ones."""
    kin = kin or Kinematics(model)
    eta = model.eta_nominal if eta is None else eta
    P = kin.positions(eta, meas.q_internal(model))
    df = pd.DataFrame({"pose": meas.pose})
    for j in range(meas.n_joints):
        df[f"q{j + 1}_deg" if model.joints[j].kind == "R" else f"q{j + 1}_mm"] = meas.q[:, j]
    for j, c in enumerate("xyz"):
        df[f"{c}_pred_mm"] = P[:, j]
    if meas.p is not None:
        d = meas.p - P
        for j, c in enumerate("xyz"):
            df[f"d{c}_mm"] = d[:, j]
        df["error_mm"] = np.linalg.norm(d, axis=1)
    return df


def _installation_info() -> int:
    """``casadical info`` without a model: versions and where the built-in problems are."""
    import platform

    import casadi

    from .. import __version__
    from ..problems import builtin_problems, problems_dir

    print(f"casadical {__version__} (python {platform.python_version()}, casadi {casadi.__version__}, "
          f"numpy {np.__version__})")
    print(f"built-in problems: {problems_dir()}")
    for name, path in builtin_problems().items():
        print(f"  {name:<10} {path}")
    print("run `casadical info NAME` or `casadical info MODEL.txt` for a model's parameter table")
    return 0


def _cmd_info(args) -> int:
    if args.model is None:
        return _installation_info()
    from ..problems import resolve_model

    m = load_model(resolve_model(args.model))
    df = info_table(m)
    with pd.option_context("display.max_rows", None, "display.width", 120):
        print(f"model: {m.source}")
        print(f"measurements available: orientation {'yes' if m.has_orientation else 'no'}, position yes")
        print(df.to_string(index=False))
    n_id = m.n_params
    print(f"\njoints: {m.n_joints} ({m.n_revolute} revolute, {m.n_prismatic} prismatic)")
    print(f"identified parameters: {n_id} (N_R = {m.n_rot} rotational, N_T = {m.n_trans} translational)")
    kind = "6 (with orientation)" if m.has_orientation else "3 (position data)"
    N = m.thesis_count
    usable = n_id - (0 if m.has_orientation else len(m.tool_rotation_names))
    verdict = "matches" if usable == N else ("exceeds: the model is redundant" if usable > N else "is below")
    data = "pose (position and orientation)" if m.has_orientation else "position"
    print(f"thesis count N = 4R + 2P + {kind[0]} = 4·{m.n_revolute} + 2·{m.n_prismatic} + {kind[0]} = {N}: "
          f"{usable} parameters usable with {data} measurements, which {verdict} it")
    print("(a count from the model alone; whether a pose set identifies them: "
          "casadical identifiability MODEL DATA.csv)")
    if m.tool_rotation_names and not m.has_orientation:
        print(f"note: tool rotations {m.tool_rotation_names} cannot be identified from positions "
              "(sec. 2.3.2); they stay at their nominal values")
    return 0


def _cmd_fk(args) -> int:
    if args.out is not None:
        preflight(args.out, [args.model, args.data], folder=False)
    m = load_model(args.model)
    meas = load_measurements(args.data, m, require_positions=False)
    df = fk_table(m, meas)
    if args.out is not None:
        atomic_write_csv(args.out, df, [args.model, args.data], float_format="%.6f")
        print(f"wrote {args.out}")
    with pd.option_context("display.max_rows", None, "display.width", 160):
        cols = ["pose"] + [c for c in df.columns if c.endswith("_pred_mm") or c.startswith("d") or c == "error_mm"]
        print(df[cols].to_string(index=False, float_format=lambda v: f"{v:.4f}"))
    if "error_mm" in df:
        e = df["error_mm"].to_numpy()
        print(f"\nposition error over {len(e)} poses: mean {e.mean():.4f} mm, rms {np.sqrt((e ** 2).mean()):.4f} mm, "
              f"max {e.max():.4f} mm (pose {df['pose'].iloc[int(np.argmax(e))]}); dx, dy, dz = measured − predicted")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="print a model's parameter table and counts (no model: the installation)")
    p.add_argument("model", nargs="?", default=None,
                   help="model file (appendix B.1 format) or a built-in problem's name (e.g. puma560); "
                        "omitted: versions and the built-in problems")
    p.set_defaults(func=_cmd_info)
    p = sub.add_parser("fk", help="forward solutions for a measurement file and their errors")
    p.add_argument("model", help="model file (appendix B.1 format)")
    p.add_argument("data", help="measurement CSV (q1..qn in deg, x,y,z in mm)")
    p.add_argument("--out", help="write the table to this CSV")
    p.set_defaults(func=_cmd_fk)
