"""``casadical info`` and ``casadical fk``."""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from ..data import load_measurements
from ..kinematics import Kinematics
from ..model import load_model
from ..outputs import preflight

__all__ = ["register", "info_table", "fk_table", "fk_arrays"]


def info_table(model) -> pd.DataFrame:
    """Parameter table of a model (name, group, role, kind, axis, unit, nominal, line, meaning).

    With joint limits a ``lower``/``upper`` pair of columns (joints, file units)
    and with priors a ``sigma`` column (identified elements, file units) are
    added before ``meaning`` (what the generated name stands for).
    """
    rows = model.parameter_table()
    df = pd.DataFrame(rows).rename(columns={"value": "nominal"})
    cols = ["name", "group", "role", "kind", "axis", "unit", "nominal", "line"]
    els = list(model.elements)
    if model.joint_limits is not None:
        df["lower"] = [
            e.lower
            if e.is_active and e.has_limits and e.lower is not None
            else (-np.inf if e.is_active and e.has_limits else np.nan)
            for e in els
        ]
        df["upper"] = [
            e.upper
            if e.is_active and e.has_limits and e.upper is not None
            else (np.inf if e.is_active and e.has_limits else np.nan)
            for e in els
        ]
        cols += ["lower", "upper"]
    if model.priors:
        df["sigma"] = [
            e.prior if (e.prior is not None and e.is_identified and not e.is_active) else np.nan for e in els
        ]
        cols += ["sigma"]
    df["meaning"] = [e.describe() for e in els]
    return df[cols + ["meaning"]]


#: poses per chunk of ``fk``: the joint values in internal units and each piece of output text exist
#: for one chunk at a time
FK_CHUNK = 65536


def fk_arrays(model, meas, eta=None, kin=None, chunk: int | None = None) -> dict:
    """Predicted positions ``pred`` (M, 3) mm and, with measured positions, ``d`` = measured − predicted
    (M, 3) mm and ``error`` (M,) mm, computed chunk by chunk (no per-pose intermediate beyond a chunk)."""
    kin = kin or Kinematics(model)
    eta = np.asarray(model.eta_nominal if eta is None else eta, float)
    chunk = chunk or FK_CHUNK
    meas.check_model(model)
    M = meas.M
    if M > 256:  # the compiled fixed-size chunks of Kinematics.positions for every chunk (same arithmetic)
        from ..batch import pose_map

        fmap = pose_map(kin.position)
        positions = lambda Q: fmap(Q, eta)[0]  # noqa: E731
    else:
        positions = lambda Q: kin.positions(eta, Q)  # noqa: E731
    pred = np.empty((M, 3))
    d = np.empty((M, 3)) if meas.p is not None else None
    for a in range(0, M, chunk):
        b = min(a + chunk, M)
        pred[a:b] = positions(model.joints_to_internal(meas.q[a:b]))
        if d is not None:
            np.subtract(meas.p[a:b], pred[a:b], out=d[a:b])
    out = {"pred": pred}
    if d is not None:
        out.update(d=d, error=np.linalg.norm(d, axis=1))
    return out


def _fk_frame(model, meas, fk: dict, a: int = 0, b: int | None = None) -> pd.DataFrame:
    """Rows a..b of the fk table (columns of :func:`fk_table`)."""
    b = meas.M if b is None else b
    df = pd.DataFrame({"pose": meas.pose[a:b]})
    for j in range(meas.n_joints):
        df[f"q{j + 1}_deg" if model.joints[j].kind == "R" else f"q{j + 1}_mm"] = meas.q[a:b, j]
    for j, c in enumerate("xyz"):
        df[f"{c}_pred_mm"] = fk["pred"][a:b, j]
    if "d" in fk:
        for j, c in enumerate("xyz"):
            df[f"d{c}_mm"] = fk["d"][a:b, j]
        df["error_mm"] = fk["error"][a:b]
    return df


def fk_table(model, meas, eta=None, kin=None) -> pd.DataFrame:
    """Predicted tool positions (mm) and their errors to the measured ones."""
    return _fk_frame(model, meas, fk_arrays(model, meas, eta, kin))


def _fk_print(model, meas, fk: dict, chunk: int | None = None) -> None:
    """Print the table as one ``DataFrame.to_string`` would, formatted chunk by chunk.

    The column widths of the whole table are known from each column's extremes
    (the longest ``%.4f`` text is that of the minimum or the maximum), so
    every chunk is laid out with them and only the first keeps its header.
    """
    fmt = lambda v: f"{v:.4f}"  # noqa: E731
    chunk = chunk or FK_CHUNK
    head = _fk_frame(model, meas, fk, 0, 0)
    cols = ["pose"] + [c for c in head.columns if c.endswith("_pred_mm") or c.startswith("d") or c == "error_mm"]
    pose = np.asarray(meas.pose)
    if pose.dtype.kind in "iu" and len(pose):  # the longest integer text is that of the min or the max
        wp = max(len(str(pose.min())), len(str(pose.max())))
    else:
        wp = int(pd.Series(pose).astype(str).str.len().max()) if len(pose) else 0
    widths = {"pose": max(len("pose"), wp)}
    arrays = {f"{c}_pred_mm": fk["pred"][:, j] for j, c in enumerate("xyz")}
    if "d" in fk:
        arrays.update({f"d{c}_mm": fk["d"][:, j] for j, c in enumerate("xyz")}, error_mm=fk["error"])
    for c in cols[1:]:
        x = arrays[c]
        widths[c] = max(len(c), len(fmt(x.min())), len(fmt(x.max()))) if len(x) else len(c)
    for a in range(0, max(meas.M, 1), chunk):
        text = _fk_frame(model, meas, fk, a, min(a + chunk, meas.M))[cols].to_string(
            index=False, float_format=fmt, col_space=widths
        )
        print(text if a == 0 else text.split("\n", 1)[1])


def _write_fk(path, model, meas, fk: dict, inputs, chunk: int | None = None) -> None:
    """The fk table as CSV, written chunk by chunk into one atomically replaced file."""
    from ..outputs import atomic_file

    chunk = chunk or FK_CHUNK
    with atomic_file(path, inputs) as tmp, open(tmp, "w", newline="") as fh:
        for a in range(0, max(meas.M, 1), chunk):
            _fk_frame(model, meas, fk, a, min(a + chunk, meas.M)).to_csv(
                fh, index=False, header=(a == 0), float_format="%.6f"
            )


def _installation_info() -> int:
    """``casadical info`` without a model: versions and where the built-in problems are."""
    import platform

    import casadi

    from .. import __version__
    from ..problems import builtin_problems, problems_dir

    print(
        f"casadical {__version__} (python {platform.python_version()}, casadi {casadi.__version__}, "  # type: ignore[attr-defined]  # casadi's stubs omit __version__
        f"numpy {np.__version__})"
    )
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
    with pd.option_context("display.max_rows", None, "display.width", 200, "display.max_colwidth", 80):
        print(f"model: {m.source}")
        print(f"measurements available: orientation {'yes' if m.has_orientation else 'no'}, position yes")
        print(df.to_string(index=False, na_rep=""))
    _print_v2(m)
    n_id = m.n_params
    print(f"\njoints: {m.n_joints} ({m.n_revolute} revolute, {m.n_prismatic} prismatic)")
    print(f"identified parameters: {n_id} (N_R = {m.n_rot} rotational, N_T = {m.n_trans} translational)")
    kind = "6 (with orientation)" if m.has_orientation else "3 (position data)"
    N = m.thesis_count
    usable = n_id - (0 if m.has_orientation else len(m.tool_rotation_names))
    verdict = "matches" if usable == N else ("exceeds: the model is redundant" if usable > N else "is below")
    data = "pose (position and orientation)" if m.has_orientation else "position"
    print(
        f"thesis count N = 4R + 2P + {kind[0]} = 4·{m.n_revolute} + 2·{m.n_prismatic} + {kind[0]} = {N}: "
        f"{usable} parameters usable with {data} measurements, which {verdict} it"
    )
    print(
        "(a count from the model alone; whether a pose set identifies them: casadical identifiability MODEL DATA.csv)"
    )
    if m.tool_rotation_names and not m.has_orientation:
        print(
            f"note: tool rotations {m.tool_rotation_names} cannot be identified from positions "
            "(sec. 2.3.2); they stay at their nominal values"
        )
    return 0


def _print_v2(m) -> None:
    """The model file v2 facts: base and tool blocks, joint limits, priors, old names."""
    print(
        "\nnames: jK.* elements before joint K, qK joint K, base.* the base block, tool.* (tool1.*, …) "
        "after the last joint; r/t = rotation/translation, k = known, x/y/z = axis, _2 = second such"
    )
    if m.base_elements:
        print(f"base block: {len(m.base_elements)} elements ({', '.join(e.name for e in m.base_elements)})")
    tools = m.tool_groups
    if len(tools) > 1:
        print(
            f"tool blocks: {', '.join(tools)} (several tool points: the solvers use one so far; "
            "calibrate, fk, identifiability, design and the exports refuse this model)"
        )
    lim = m.joint_limits_file_units
    if lim is not None:
        print(
            "joint limits: "
            + "; ".join(
                f"{e.name} [{lim[j, 0]:g}, {lim[j, 1]:g}] {e.unit}" if e.has_limits else f"{e.name} none"
                for j, e in enumerate(m.joints)
            )
        )
    if m.priors:
        print("priors (σ, file units): " + ", ".join(f"{n} {v:g}" for n, v in m.priors.items()))
    if m.aliases:
        print(
            "old names still accepted (--fixed, parameters.csv): "
            + ", ".join(f"{o} = {n}" for o, n in m.aliases.items())
        )


def _cmd_fk(args) -> int:
    if args.out is not None:
        preflight(args.out, [args.model, args.data], folder=False)
    m = load_model(args.model)
    meas = load_measurements(args.data, m, require_positions=False)
    if len(m.tool_groups) > 1 or meas.n_targets > 1:
        return _fk_targets(args, m, meas)
    fk = fk_arrays(m, meas)
    if args.out is not None:
        _write_fk(args.out, m, meas, fk, [args.model, args.data])
        print(f"wrote {args.out}")
    with pd.option_context("display.max_rows", None, "display.width", 160):
        _fk_print(m, meas, fk)
    if "error" in fk:
        e = fk["error"]
        assert meas.pose is not None  # filled by Measurements
        print(
            f"\nposition error over {len(e)} poses: mean {e.mean():.4f} mm, rms {np.sqrt((e**2).mean()):.4f} mm, "
            f"max {e.max():.4f} mm (pose {meas.pose[int(np.argmax(e))]}); dx, dy, dz = measured − predicted"
        )
    return 0


def _fk_targets(args, m, meas) -> int:
    """``fk`` of a model with one tool block per target: the table per target (column ``target``)."""
    from ..observations.targets import split_targets

    if meas.p is not None or meas.targets is not None:
        split_targets(m, meas)  # the target count must be the tool block count (the error names the fix)
    frames = []
    for k, g in enumerate(m.tool_groups):
        sub, _ = m.single_tool(g)
        mk = meas.target(k) if meas.targets is not None else meas  # no positions: every pose
        df = _fk_frame(sub, mk, fk_arrays(sub, mk))
        df.insert(1, "target", (meas.target_labels or range(1, len(m.tool_groups) + 1))[k])
        frames.append(df)
    df = pd.concat(frames, ignore_index=True)
    if args.out is not None:
        from ..outputs import atomic_write_csv

        atomic_write_csv(args.out, df, inputs=[args.model, args.data], float_format="%.6f")
        print(f"wrote {args.out}")
    with pd.option_context("display.max_rows", None, "display.width", 160):
        print(df.drop(columns=[c for c in df.columns if c.startswith("q")]).to_string(index=False))
    if "error_mm" in df:
        per = df.groupby("target", sort=False)["error_mm"].agg(["mean", "max"])
        print(
            "\nposition error per target (mm, mean/max): "
            + ", ".join(f"{t}: {r['mean']:.4f}/{r['max']:.4f}" for t, r in per.iterrows())
            + "; dx, dy, dz = measured − predicted"
        )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="print a model's parameter table and counts (no model: the installation)")
    p.add_argument(
        "model",
        nargs="?",
        default=None,
        help="model file (appendix B.1 format) or a built-in problem's name (e.g. puma560); "
        "omitted: versions and the built-in problems",
    )
    p.set_defaults(func=_cmd_info)
    p = sub.add_parser("fk", help="forward solutions for a measurement file and their errors")
    p.add_argument("model", help="model file (appendix B.1 format)")
    p.add_argument("data", help="measurement CSV (q1..qn in deg, x,y,z in mm)")
    p.add_argument("--out", help="write the table to this CSV")
    p.set_defaults(func=_cmd_fk)
