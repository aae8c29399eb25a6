"""``casadical compensate``: joint commands (and controller-frame targets) that make the calibrated robot
reach its targets, for a controller that only knows the nominal model; program transfer with ``--source``.

Writes ``compensated.csv`` (one row per target), ``report.md`` and ``figures/compensation.png`` as one set.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .options import OUT_HELP, default_out

__all__ = ["register", "read_targets", "load_calibrated", "report_markdown"]

_ROT = [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]


class TargetError(ValueError):
    """A targets CSV that cannot be used (the message names the file, row and column)."""


def _numbers(path: Path, rows: list[list[str]], cols: list[int], names: list[str]) -> np.ndarray:
    """The named columns of ``rows`` (data rows, file row = index + 2) as floats; TargetError on a bad cell."""
    from ..model import cell_float

    out = np.empty((len(rows), len(cols)))
    for i, r in enumerate(rows):
        if len(r) <= max(cols):
            raise TargetError(f"{path}: row {i + 2}: has {len(r)} cells, the header names {max(cols) + 1} columns")
        for k, (j, nm) in enumerate(zip(cols, names)):
            out[i, k] = cell_float(r[j].strip(), f"{path}: row {i + 2}, column {nm!r}", TargetError)
    return out


def read_targets(path: str | Path, n: int) -> dict:
    """A targets CSV: ``pose`` label; ``x, y, z`` mm (+ ``r11..r33``) and/or ``q1..qn`` (deg/mm).

    Returns a dict with ``labels``, ``p`` (M, 3) or None, ``R`` (M, 3, 3) or None, ``q`` (M, n) file units
    or None.
    """
    from ..model import read_text_file

    path = Path(path)
    fast = _read_fast(path, n)
    if fast is not None:
        return fast
    text = read_text_file(path, "targets file", TargetError)
    rows = [r for r in csv.reader(text.splitlines()) if any(c.strip() for c in r)]
    if not rows:
        raise TargetError(
            f"{path}: the file is empty; expected a header 'pose,x,y,z[,r11..r33][,q1..qn]' "
            "or 'pose,q1..qn' and one row per target"
        )
    head = [h.strip().lower() for h in rows[0]]
    idx = {h: j for j, h in enumerate(head)}
    if len(idx) != len(head):
        dup = sorted({h for h in head if head.count(h) > 1})
        raise TargetError(f"{path}: row 1: duplicate column {dup[0]!r}; rename or remove one")
    body = rows[1:]
    if not body:
        raise TargetError(f"{path}: the file has a header but no targets")
    qn = [f"q{j + 1}" for j in range(n)]
    has_q = [c in idx for c in qn]
    extra_q = [h for h in head if h.startswith("q") and h[1:].isdigit() and h not in qn]
    if extra_q or (any(has_q) and not all(has_q)):
        raise TargetError(
            f"{path}: row 1: the robot has {n} joints: give all of q1..q{n} or none "
            f"(found {[c for c in head if c.startswith('q') and c[1:].isdigit()]})"
        )
    has_p = [c in idx for c in "xyz"]
    if any(has_p) and not all(has_p):
        raise TargetError(f"{path}: row 1: give all of x, y, z (mm) or none")
    has_r = [c in idx for c in _ROT]
    if any(has_r) and not all(has_r):
        raise TargetError(
            f"{path}: row 1: give all of r11..r33 or none (missing {[c for c, h in zip(_ROT, has_r) if not h]})"
        )
    if all(has_r) and not all(has_p):
        raise TargetError(f"{path}: row 1: rotations r11..r33 need the position columns x, y, z too")
    if not all(has_p) and not all(has_q):
        raise TargetError(
            f"{path}: row 1: no targets: give Cartesian columns x, y, z (mm) or joint columns "
            f"q1..q{n} (deg/mm); header is {','.join(rows[0])[:80]!r}"
        )
    labels = [
        r[idx["pose"]].strip() if "pose" in idx and len(r) > idx["pose"] else str(i + 1) for i, r in enumerate(body)
    ]
    out: dict[str, Any] = {"labels": labels, "p": None, "R": None, "q": None}
    if all(has_p):
        out["p"] = _numbers(path, body, [idx[c] for c in "xyz"], list("xyz"))
    if all(has_r):
        R = _numbers(path, body, [idx[c] for c in _ROT], _ROT).reshape(-1, 3, 3)
        from ..data import ORTHO_REJECT, rotation_deviation

        dev = rotation_deviation(R)
        if (dev > ORTHO_REJECT).any():
            i = int(np.argmax(dev))
            raise TargetError(
                f"{path}: row {i + 2}: r11..r33 is not a rotation (RᵀR − I up to {dev[i]:.2g}); "
                "give an orthonormal matrix, row by row"
            )
        U, _, Vt = np.linalg.svd(R)  # the nearest rotation (printed matrices are rounded), as the data reader allows
        out["R"] = U @ Vt
    if all(has_q):
        out["q"] = _numbers(path, body, [idx[c] for c in qn], qn)
    return out


#: above this size (bytes) a targets CSV is parsed by pandas' C reader first (the careful reader names a bad cell)
FAST_BYTES = 1 << 20


def _read_fast(path: Path, n: int) -> dict | None:
    """Large well-formed files in one pandas pass; None (→ the careful reader and its messages) otherwise."""
    import pandas as pd

    from ..outputs import check_input_file

    try:
        check_input_file(path, "targets file")
        if path.stat().st_size < FAST_BYTES:
            return None
        df = pd.read_csv(path, skipinitialspace=True, encoding="utf-8-sig")  # numeric labels stay numbers
    except Exception:  # any doubt: the careful reader decides and explains
        return None
    df.columns = [str(c).strip().lower() for c in df.columns]
    cols = {"p": list("xyz"), "R": _ROT, "q": [f"q{j + 1}" for j in range(n)]}
    out = {"labels": df["pose"].to_numpy() if "pose" in df else np.arange(1, len(df) + 1)}
    extra = [c for c in df.columns if c.startswith("q") and c[1:].isdigit() and c not in cols["q"]]
    if extra or len(set(df.columns)) != len(df.columns):
        return None
    for key, names in cols.items():
        have = [c in df.columns for c in names]
        if any(have) and not all(have):
            return None
        if not all(have):
            out[key] = None
            continue
        a = df[names].to_numpy()
        if a.dtype != np.float64 or not np.isfinite(a).all():
            return None
        out[key] = a
    if out["R"] is not None:
        from ..data import ORTHO_REJECT, rotation_deviation

        R = out["R"].reshape(-1, 3, 3)
        if out["p"] is None or (rotation_deviation(R) > ORTHO_REJECT).any():
            return None
        U, _, Vt = np.linalg.svd(R)
        out["R"] = U @ Vt
    if out["p"] is None and out["q"] is None:
        return None
    return out


def load_calibrated(model_path: str, params: str | None, method: str | None = None):
    """The calibrated model (``params``: parameters.csv of a calibrate folder applied to the model) and the
    covariance file next to it (or None)."""
    from ..codegen import read_parameters_csv
    from ..model import load_model

    model = load_model(model_path)
    if params:
        eta = read_parameters_csv(params, model, method)
        assert isinstance(eta, np.ndarray)  # with a model: eta in model order
        model = model.with_parameters(eta, source=model_path)
        folder = Path(params) if Path(params).is_dir() else Path(params).parent
        cov = folder / "covariance.csv"
    else:
        stem = Path(model_path).stem
        label = stem[len("model_") :] if stem.startswith("model_") else None
        cov = Path(model_path).parent / (f"covariance_{label}.csv" if label else "covariance.csv")
    return model, (cov if cov.is_file() else None)


def _tcp(text: str) -> list[float]:
    try:
        v = [float(t) for t in text.split(",")]
    except ValueError:
        v = []
    if len(v) not in (3, 6) or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z or X,Y,Z,RX,RY,RZ (mm, deg); got {text!r}")
    return v


def _cmd_compensate(args: argparse.Namespace) -> int:
    from ..compensation import compensate, read_covariance_csv
    from ..data import load_measurements
    from ..model import load_model
    from ..outputs import OutputSet, preflight

    inputs = [args.cal_model, args.targets, args.nominal] + [p for p in (args.source, args.params, args.poses) if p]
    preflight(args.out, inputs)
    cal, cov_path = load_calibrated(args.cal_model, args.params)
    nominal = load_model(args.nominal)
    source = load_model(args.source) if args.source else None
    t = read_targets(args.targets, cal.n_joints)
    notes = []
    cov = read_covariance_csv(cov_path, cal) if cov_path else None
    cal, nominal, cov = _tool_block(args, cal, nominal, cov)
    if cov is None:
        notes.append(f"no covariance.csv beside {args.cal_model} (or in --params): sigma_pred_mm is empty")
    poses = None
    if args.poses:
        poses = cal.joints_to_internal(load_measurements(args.poses, cal, require_positions=False).q)
    q = cal.joints_to_internal(t["q"]) if t["q"] is not None else None
    if t["p"] is not None:
        if source is not None:
            raise TargetError(
                f"{args.targets}: --source transfers joint targets (q1..qn only); this file has "
                "Cartesian columns x, y, z"
            )
        T = np.tile(np.eye(4), (len(t["p"]), 1, 1))
        T[:, :3, 3] = t["p"]
        if t["R"] is not None:
            T[:, :3, :3] = t["R"]
        targets = T if t["R"] is not None else t["p"]
    else:
        targets = None
    res = compensate(
        cal, nominal, targets, q, source=source, tcp=args.tcp, covariance=cov, poses=poses, labels=t["labels"]
    )
    notes += res.notes
    with OutputSet(args.out, command="compensate", inputs=inputs) as o:
        _write_csv(o, res.values)
        fig = None if not args.figures else _figure(res, o.path("figures/compensation.png"))
        o.write_text("report.md", report_markdown(res, args, notes, fig))
    _print_summary(res, notes, args.out, not args.figures)
    return 0


def _tool_block(args, cal, nominal, cov):
    """A calibrated model with one tool block per target: the chain of ``--tool-block K`` only (its
    covariance the marginal of that chain's parameters; the nominal model's K-th block if it has as many)."""
    tools = cal.tool_groups
    k = getattr(args, "tool_block", None)
    if len(tools) <= 1:
        if k not in (None, 1):
            raise ValueError(f"--tool-block {k}: {args.cal_model} has one tool block")
        return cal, nominal, cov
    if k is None or not 1 <= k <= len(tools):
        raise ValueError(
            f"{args.cal_model}: the model has {len(tools)} tool blocks ({', '.join(tools)}), one per target: "
            f"choose the tool point of the targets with --tool-block K (1..{len(tools)})"
        )
    sub, idx = cal.single_tool(tools[k - 1])
    if cov is not None:
        rename = {cal.names[i]: n for i, n in zip(idx, sub.names)}
        names, C = cov
        keep = [j for j, n in enumerate(names) if n in rename]
        cov = ([rename[names[j]] for j in keep], C[np.ix_(keep, keep)])
    if len(nominal.tool_groups) == len(tools):
        nominal = nominal.single_tool(nominal.tool_groups[k - 1])[0]
    return sub, nominal, cov


def _write_csv(o, df, rows: int = 100_000) -> None:
    """compensated.csv: pandas for small tables, pyarrow's writer slice by slice for large ones (~10× faster
    than pandas; slices keep the Arrow copy of 10⁶ rows out of memory)."""
    try:
        import pyarrow as pa
        import pyarrow.csv as pcsv
    except ImportError:
        pa = None
    if pa is None or len(df) <= 1000:
        o.write_csv("compensated.csv", df, float_format="%.12g")
        return
    first = pa.Table.from_pandas(df.iloc[:rows], preserve_index=False, nthreads=1)
    with pcsv.CSVWriter(
        o.path("compensated.csv"), first.schema, write_options=pcsv.WriteOptions(quoting_style="needed")
    ) as w:
        w.write_table(first)
        for a in range(rows, len(df), rows):
            w.write_table(
                pa.Table.from_pandas(df.iloc[a : a + rows], schema=first.schema, preserve_index=False, nthreads=1)
            )


def _print_summary(res, notes, out, no_fig: bool = False) -> None:
    v = res.values
    for n in notes:
        print(f"casadical compensate: note: {n}", file=sys.stderr)
    counts = v["status"].value_counts().to_dict()
    ok = v["status"] == "ok"
    print(f"{len(v)} {res.kind} targets: " + ", ".join(f"{k} {counts[k]}" for k in counts))
    if ok.any():
        print(
            f"error before: mean {v['error_before_mm'][ok].mean():.4g} mm, max {v['error_before_mm'][ok].max():.4g} mm;"
            f" after: max {v['error_after_mm'][ok].max():.3g} mm"
        )
    print(f"wrote {out}/: compensated.csv, report.md" + ("" if no_fig else ", figures/compensation.png"))


def _figure(res, path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = res.values
    step = max(1, len(v) // 20_000)  # a figure of every target of 10⁶ says no more than of 2·10⁴
    v = v.iloc[::step]
    x = np.arange(0, len(res.values), step)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].semilogy(x, np.maximum(v["error_before_mm"], 1e-16), ".", label="before (nominal IK)")
    ax[0].semilogy(x, np.maximum(v["error_after_mm"], 1e-16), ".", label="after (solve residual)")
    ax[0].set_xlabel("target")
    ax[0].set_ylabel("position error (mm)")
    ax[0].legend()
    ax[1].plot(x, v["sigma_pred_mm"], ".")
    ax[1].set_xlabel("target")
    ax[1].set_ylabel("sigma_pred (mm)")
    ax[1].set_title("predicted RMS error of the compensated point")
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.14, top=0.9, wspace=0.3)  # tight_layout: 1 s more
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return "figures/compensation.png"


def _stats(x) -> str:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return "–" if not x.size else f"{x.mean():.4g} / {np.percentile(x, 95):.4g} / {x.max():.4g}"


def report_markdown(res, args, notes, fig: str | None) -> str:
    """The compensation report: inputs, T_reg, error statistics before/after, sigma_pred, statuses."""
    v = res.values
    ok = v["status"] == "ok"
    T = res.T_reg
    lines = [
        f"# casadical compensate: {len(v)} {res.kind} targets",
        "",
        f"- calibrated model: `{args.cal_model}`" + (f" with `{args.params}`" if args.params else ""),
        f"- nominal (controller) model: `{args.nominal}`",
        f"- targets: `{args.targets}`",
    ]
    if args.source:
        lines.append(f"- source robot (program transfer): `{args.source}`")
    lines += [
        f"- matched: {'pose (position and rotation)' if res.pose_targets else 'position only'}"
        + (f"; TCP {args.tcp}" if args.tcp else ""),
        "",
        "## Registration T_reg (controller frame → measurement frame, mm)",
        "",
        "```",
    ]
    lines += ["  ".join(f"{T[i, j]: .9f}" for j in range(4)) for i in range(4)]
    lines += [
        "```",
        "",
        f"RMS residual of the registration: {res.registration_rms_mm:.4g} mm",
        "",
        "## Errors (mean / p95 / max over ok targets)",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| error before, mm | {_stats(v['error_before_mm'][ok])} |",
        f"| rotation error before, deg | {_stats(v['rot_error_before_deg'][ok])} |",
        f"| error after (solve residual), mm | {_stats(v['error_after_mm'][ok])} |",
        f"| rotation error after, deg | {_stats(v['rot_error_after_deg'][ok])} |",
        f"| sigma_pred, mm | {_stats(v['sigma_pred_mm'][ok])} |",
        "",
        "## Status",
        "",
        "| status | targets |",
        "|---|---|",
    ]
    lines += [f"| {k} | {c} |" for k, c in v["status"].value_counts().items()]
    lines += ["", f"![before/after and sigma_pred]({fig})" if fig else "(no figure: --no-figures)", ""]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(lines)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``compensate`` subcommand."""
    p = sub.add_parser(
        "compensate",
        help="joint commands that make the calibrated robot reach its targets",
        description="For each target of TARGETS.csv (Cartesian x,y,z[,r11..r33] mm in the "
        "measurement frame with optional seed q1..qn; or joint targets q1..qn deg/mm; "
        "or, with --source, joints taught on robot A), the joints closest to the seed "
        "at which the calibrated robot reaches the target, and the controller-frame "
        "pose FK_nom of them. Writes compensated.csv, report.md and a figure.",
        epilog="Taught points already reach their spot on their own robot: do not compensate "
        f"them (use --source to move them to another robot). Output folders: {OUT_HELP}.",
    )
    p.add_argument(
        "cal_model",
        metavar="CAL_MODEL",
        help="calibrated model.txt from 'casadical calibrate' (or a nominal model with --params)",
    )
    p.add_argument("targets", metavar="TARGETS.csv", help="targets, one per row, with a pose label")
    p.add_argument(
        "--nominal",
        required=True,
        metavar="NOMINAL_MODEL",
        help="the model the controller believes in (its root frame is the controller frame)",
    )
    p.add_argument("--out", default=default_out("compensate"), metavar="DIR", help="output folder")
    p.add_argument(
        "--tcp",
        type=_tcp,
        default=None,
        metavar="X,Y,Z[,RX,RY,RZ]",
        help="production tool in the last joint's frame (mm, deg; Trans·Rx·Ry·Rz); default: the calibrated tool point",
    )
    p.add_argument(
        "--source",
        metavar="CAL_MODEL_A",
        default=None,
        help="program transfer: the calibrated model of the robot the joint targets were taught on",
    )
    p.add_argument(
        "--params",
        metavar="DIR",
        default=None,
        help="a calibrate output folder: its parameters.csv and covariance.csv apply to CAL_MODEL",
    )
    p.add_argument(
        "--poses",
        metavar="DATA.csv",
        default=None,
        help="registration poses (the calibration measurements' q1..qn); default 1000 seeded "
        "configurations within the joint ranges",
    )
    p.add_argument(
        "--tool-block",
        type=int,
        default=None,
        metavar="K",
        help="with one tool block per target (tool1, tool2, …): the tool point the targets are for",
    )
    p.add_argument(
        "--figures", action=argparse.BooleanOptionalAction, default=True, help="draw figures/compensation.png"
    )
    p.set_defaults(func=_cmd_compensate)


# ---------------------------------------------------------------------------
# export-c --compensate (the flags and the command; cli/codegen.py calls these)


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    """``--compensate``, ``--nominal``, ``--tcp``, ``--poses`` of ``export-c``."""
    g = p.add_argument_group("compensation filter (--compensate)")
    g.add_argument(
        "--compensate",
        action="store_true",
        help="write NAME_compensate.c/.h instead: NAME_compensate(q_in, q_out, status), the joints at "
        "which MODEL (calibrated) reaches T_reg·FK_nominal(q_in), for a controller-side program filter",
    )
    g.add_argument("--nominal", metavar="NOMINAL_MODEL", default=None, help="the controller's model (--compensate)")
    g.add_argument(
        "--tcp",
        type=_tcp,
        default=None,
        metavar="X,Y,Z[,RX,RY,RZ]",
        help="production tool in the last joint's frame (mm, deg), as in 'compensate'",
    )
    g.add_argument(
        "--poses",
        metavar="DATA.csv",
        default=None,
        help="registration poses for T_reg (the calibration measurements), as in 'compensate'",
    )


def cmd_export_compensate(args: argparse.Namespace, prefix: str) -> int:
    """``export-c CAL_MODEL --compensate --nominal NOMINAL_MODEL``."""
    from ..compensation_c import export_compensate_c
    from ..data import load_measurements
    from ..model import load_model

    if not args.nominal:
        raise ValueError("--compensate needs --nominal NOMINAL_MODEL (the model the controller believes in)")
    cal, _ = load_calibrated(args.model, args.params, args.method)
    nominal = load_model(args.nominal)
    poses = None
    if args.poses:
        poses = cal.joints_to_internal(load_measurements(args.poses, cal, require_positions=False).q)
    inputs = [args.model, args.nominal] + [p for p in (args.params, args.poses) if p]
    r = export_compensate_c(cal, nominal, args.out, prefix, args.tcp, poses, inputs)
    print(f"wrote {r['c']}\nwrote {r['h']}")
    print(
        f"{prefix}_compensate matches the {'pose' if r['pose'] else 'position'} of T_reg·FK_nominal(q_in); "
        f"T_reg RMS over its poses {r['compensator'].registration_rms_mm:.4g} mm"
    )
    print(f"\nbuild:\n  cd {args.out}\n  {r['build']}")
    return 0
