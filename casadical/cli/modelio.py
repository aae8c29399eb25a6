"""``casadical import-urdf|export-urdf|import-dh|export-dh``: robot descriptions in and out."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd

from ..model import MAX_ABS_VALUE, ModelError, load_model
from ..outputs import atomic_write_text, check_input_file

__all__ = ["register", "parse_tool"]


def parse_tool(text: str | None, what: str = "--tool") -> tuple[float, float, float]:
    """``X,Y,Z`` (mm) → floats, with an error naming the option (finite, within the model files' ±1e6 mm)."""
    if text is None:
        return (0.0, 0.0, 0.0)
    parts = [p for p in text.replace(" ", ",").split(",") if p]
    try:
        v = tuple(float(p) for p in parts)
    except ValueError:
        v = ()
    if len(v) != 3 or not all(np.isfinite(v)):
        raise ValueError(f"{what} {text!r}: give three finite numbers in mm, e.g. {what} 0,0,120")
    if max(abs(x) for x in v) > MAX_ABS_VALUE["T"]:
        raise ValueError(
            f"{what} {text!r}: a coordinate beyond {MAX_ABS_VALUE['T']:g} mm is not a plausible "
            "tool point; give it in mm"
        )
    return v


def parse_tools(texts: list[str] | None) -> list[tuple[float, float, float]] | None:
    """Every ``--tool`` (given once per tool point) → list of points; None when none was given."""
    return [parse_tool(t) for t in texts] if texts else None


#: ``--tool -30,45,110``: argparse takes an argument starting with '-' for an option unless it looks like a
#: negative number; with this pattern a '-' followed by a digit or '.' is a value (no option starts so)
_NEGATIVE_VALUE = re.compile(r"^-\.?\d")


def _mkparent(out: str | Path) -> None:
    """Create the folder of an output file (as ``calibrate --out`` creates its folder)."""
    Path(out).absolute().parent.mkdir(parents=True, exist_ok=True)


def _eta(model, params: str | None, method: str | None):
    """Parameters from a parameters.csv (or the model's own values)."""
    if method and not params:
        raise ValueError("--method selects a method's estimates in --params; give --params DIR/parameters.csv too")
    if not params:
        return model.eta_nominal, f"the values of {model.source}"
    from ..codegen import read_parameters_csv

    return read_parameters_csv(params, model, method=method), f"{params}" + (f" (method {method})" if method else "")


def _print_import(im, out: str) -> None:
    m = im.model
    red = im.reduction
    print(
        f"wrote {out}: {m.n_joints} joints ({m.n_revolute} revolute, {m.n_prismatic} prismatic), "
        f"{m.n_params} identified parameters (N_R = {m.n_rot}, N_T = {m.n_trans}), "
        f"measurement line {','.join('a' if f else 'n' for f in m.flags)}"
    )
    if red.fixed:
        print(
            f"structural identifiability: {len(red.fixed)} parameter(s) depend on those before them "
            f"(base, tool, then the chain) and were fixed at their values:"
        )
        for d in im.describe_fixed():
            print(f"  {d}")
    elif red.rank < m.n_params:  # --keep-redundant: the check ran, nothing was fixed
        print(
            f"structural identifiability: rank {red.rank} of {m.n_params} at the URDF's values; all kept "
            "(--keep-redundant): calibrate fixes the redundant ones near the start, or give priors"
        )
    else:
        print("structural identifiability: every candidate parameter is identifiable")
    if m.n_params < m.thesis_count and im.identify == "joint-offsets":
        print(
            f"note: {m.n_params} identified < the thesis count 4R + 2P + {6 if m.has_orientation else 3} = "
            f"{m.thesis_count}, as asked: --identify joint-offsets identifies the joint zero offsets, the "
            "base transform and the tool, not the full geometry (use --identify full or dh for that)"
        )
    elif m.n_params < m.thesis_count:
        print(
            f"note: {m.n_params} identified < the thesis count 4R + 2P + {6 if m.has_orientation else 3} = "
            f"{m.thesis_count}: the check runs at the start values, and these sit at a special point "
            "(e.g. the tool point on the last joint's axis, which hides that joint's offset from position "
            "measurements); if the real tool is off that axis, give --tool a start near it"
        )
    if m.joint_limits is not None:
        n_lim = sum(1 for e in m.joints if e.has_limits)
        print(f"joint limits: {n_lim} of {m.n_joints} joints (see casadical info {out})")


def _cmd_import_urdf(args) -> int:
    from ..urdf import import_urdf

    check_input_file(args.urdf, "URDF file")
    im = import_urdf(
        args.urdf,
        args.base,
        args.tip,
        parse_tools(args.tool) or [parse_tool(None)],
        args.identify,
        args.measure,
        keep_redundant=args.keep_redundant,
    )
    _mkparent(args.out)
    atomic_write_text(args.out, im.text, inputs=[args.urdf])
    _print_import(im, args.out)
    return 0


def _urdf_links(args, text: str) -> tuple[str, str, int]:
    from ..urdf import urdf_options

    opts = urdf_options(text)
    base = args.base or opts.get("base")
    tip = args.tip or opts.get("tip")
    if not base or not tip:
        raise ModelError(
            f"{args.model}: no '! urdf: base=... tip=...' line (the model was not written by "
            "import-urdf, or its comments were removed); give --base and --tip"
        )
    try:
        n_base = int(opts.get("base-block", "6"))
    except ValueError:
        raise ModelError(
            f"{args.model}: 'base-block={opts.get('base-block')}' in the urdf line is not a number"
        ) from None
    return base, tip, n_base


def _n_base(model, n_base: int) -> int:
    """The v2 base block's size when the model has one (the header's base-block= for v1 files)."""
    return len(model.base_elements) or n_base


def _placement_frame(B) -> pd.DataFrame:
    """The base placement as a frames table (import-dh's --frames columns)."""
    import pandas as pd

    from ..dh import FRAME_COLUMNS
    from ..modelbuild import matrix_to_rpy

    rpy = np.degrees(matrix_to_rpy(B))
    return pd.DataFrame(
        [
            {
                "frame": "base",
                "x_mm": B[0, 3],
                "y_mm": B[1, 3],
                "z_mm": B[2, 3],
                "roll_deg": rpy[0],
                "pitch_deg": rpy[1],
                "yaw_deg": rpy[2],
            }
        ],
        columns=FRAME_COLUMNS,
    )


def _cmd_export_urdf(args) -> int:
    from ..outputs import atomic_write_csv
    from ..urdf import base_attachable, base_placement, export_urdf

    check_input_file(args.template, "template URDF")
    model = load_model(args.model)
    base, tip, n_base = _urdf_links(args, Path(args.model).read_text())
    n_base = _n_base(model, n_base)
    eta, source = _eta(model, args.params, args.method)
    moving = base_attachable(args.template, base) if n_base and not args.no_base else []
    attach = bool(n_base) and not args.no_base and not moving
    text = export_urdf(args.template, model, eta, base, tip, n_base, include_base=attach)
    inputs = [args.template, args.model] + ([args.params] if args.params else [])
    _mkparent(args.out)
    atomic_write_text(args.out, text, inputs=inputs)
    print(
        f"wrote {args.out}: {args.template} with the calibrated origins of the joints {base} -> {tip} "
        f"from {source}; added "
        + (
            ", ".join(f"calibrated_tool_{k}_joint" for k in range(1, len(model.tool_groups) + 1))
            if len(model.tool_groups) > 1
            else "calibrated_tool_joint"
        )
        + (" and calibrated_base_joint (root measurement_frame)" if attach else "")
    )
    if n_base and not attach:  # never drop the identified base placement silently
        ppath = Path(args.out).with_name(f"{Path(args.out).stem}_base.csv")
        atomic_write_csv(
            ppath,
            _placement_frame(base_placement(args.template, model, eta, base, tip, n_base)),
            inputs=inputs,
            float_format="%.17g",
        )
        why = f"--base {base} is below the moving joints {moving} of the root" if moving else "--no-base"
        print(
            f"wrote {ppath}: the calibrated placement of {base} in the measurement frame ({why}); "
            f"measurement-frame positions = that placement composed with FK from {base} of {args.out}"
        )
    return 0


def _cmd_import_dh(args) -> int:
    from ..dh import import_dh

    check_input_file(args.table, "DH table")
    im = import_dh(args.table, args.convention, parse_tools(args.tool), args.identify, args.measure, args.frames)
    _mkparent(args.out)
    atomic_write_text(args.out, im.text, inputs=[args.table] + ([args.frames] if args.frames else []))
    _print_import(im, args.out)
    return 0


def frames_path(out: str | Path) -> Path:
    """``TABLE_frames.csv`` beside ``TABLE.csv``."""
    out = Path(out)
    return out.with_name(f"{out.stem}_frames{out.suffix or '.csv'}")


def _cmd_export_dh(args) -> int:
    from ..dh import dh_options, export_dh
    from ..outputs import atomic_write_csv

    model = load_model(args.model)
    opts = dh_options(Path(args.model).read_text())
    n_base = int(opts.get("base-block", "0")) if args.base_block is None else args.base_block
    n_base = _n_base(model, n_base) if args.base_block is None else n_base
    eta, source = _eta(model, args.params, args.method)
    table, frames = export_dh(model, eta, args.convention, n_base)
    inputs = [args.model] + ([args.params] if args.params else [])
    fpath = frames_path(args.out)
    _mkparent(args.out)
    atomic_write_csv(args.out, table, inputs=inputs, float_format="%.17g")
    atomic_write_csv(fpath, frames, inputs=inputs, float_format="%.17g")
    print(
        f"wrote {args.out} ({len(table)} joints, {args.convention} DH, from {source}) and {fpath} "
        f"(base: measurement frame -> DH frame 0; tool in the last DH frame); "
        f"import them with: casadical import-dh {args.out} --convention {args.convention} --frames {fpath}"
    )
    return 0


def _cmd_upgrade_model(args) -> int:
    from dataclasses import replace

    from ..dh import dh_options
    from ..model import RobotModel, format_v2, read_text_file
    from ..modelbuild import source_notes

    model = load_model(args.model)
    text = read_text_file(args.model, "model file", ModelError)
    header, notes = source_notes(model, text)
    n_base = 0 if model.base_elements else int(dh_options(text).get("base-block", "0") or 0)
    first = next(i for i, e in enumerate(model.elements) if e.is_active)
    if 0 < n_base <= first:  # an import's base transform (header base-block=N) becomes the v2 base block
        els = tuple(replace(e, group="base") if i < n_base else e for i, e in enumerate(model.elements))
        model = RobotModel(model.flags, els, model.source)
    _mkparent(args.out)
    atomic_write_text(args.out, format_v2(model, notes, header), inputs=[args.model])
    print(
        f"wrote {args.out}: {args.model} as a version-2 model file ({model.n_joints} joints, {model.n_params} "
        "identified parameters; values and comments kept)"
    )
    renamed = model.aliases
    if renamed:
        print(
            "renamed (the old names are still accepted where a name is read): "
            + ", ".join(f"{old} -> {new}" for old, new in renamed.items())
        )
    return 0


def _common_import(p) -> None:
    p._negative_number_matcher = _NEGATIVE_VALUE  # --tool -30,45,110 (argparse's private hook; tested)
    p.add_argument(
        "--tool",
        metavar="X,Y,Z",
        action="append",
        help="tool point in mm in the last frame (identified; default 0,0,0); once per tool point: "
        "several give the tool blocks tool1, tool2, … (model file v2), measured as targets 1, 2, … "
        "(data columns x1,y1,z1,x2,…; docs/setups/targets.md); a negative first coordinate works: --tool -10,0,5",
    )
    p.add_argument(
        "--measure",
        default="position",
        choices=["position", "pose"],
        help="measurement line of the model: positions only (default) or full poses",
    )
    p.add_argument("--out", required=True, metavar="MODEL.txt", help="model file to write (appendix B.1 format)")


def _common_export(p) -> None:
    p.add_argument("model", help="model file from import-urdf/import-dh, or DIR/model.txt from calibrate")
    p.add_argument(
        "--params",
        metavar="CSV",
        help="parameters.csv from 'casadical calibrate' (or its folder); default: the model's values",
    )
    p.add_argument("--method", metavar="NAME", help="which method's estimates when --params holds several")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``import-urdf``, ``export-urdf``, ``import-dh`` and ``export-dh``."""
    _register_import_urdf(sub)
    _register_export_urdf(sub)
    _register_import_dh(sub)
    _register_export_dh(sub)
    _register_upgrade_model(sub)


def _register_import_urdf(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "import-urdf",
        help="a URDF's base→tip chain as a model file",
        description="Write the chain BASE -> TIP of an expanded URDF (not xacro) as a model file: "
        "each joint origin xyz, then rpy (Rz·Ry·Rx), then the joint; fixed joints merged "
        "into the next origin; a base transform (measurement frame -> BASE) and the tool "
        "point identified; reduced to a structurally identifiable set.",
    )
    p.add_argument("urdf", help="URDF file")
    p.add_argument("--base", required=True, metavar="LINK", help="first link of the chain (robot base)")
    p.add_argument("--tip", required=True, metavar="LINK", help="last link (the tool point is in its frame)")
    p.add_argument(
        "--identify",
        default="full",
        choices=["full", "joint-offsets", "dh"],
        help="full: all origins (6 per joint); joint-offsets: joint zero offsets; dh: 4 DH-like "
        "parameters per joint, Hayati's beta for parallel axes (default: full)",
    )
    p.add_argument(
        "--keep-redundant",
        action="store_true",
        help="keep every candidate parameter identified instead of reducing to an identifiable set at the "
        "URDF's values (a URDF that rounds π to 3.1416 misleads that check); calibrate then fixes the "
        "redundant ones near the start, or use --prior-rot/--prior-trans (docs/setups/priors.md)",
    )
    _common_import(p)
    p.set_defaults(func=_cmd_import_urdf)


def _register_export_urdf(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export-urdf",
        help="the template URDF with calibrated joint origins",
        description="Write the template URDF with the calibrated origins of the chain's joints, "
        "a fixed joint calibrated_tool_joint to a link calibrated_tool and (unless "
        "--no-base) calibrated_base_joint from a new root link measurement_frame. "
        "Nothing else in the file changes.",
    )
    _common_export(p)
    p.add_argument("--template", required=True, metavar="ROBOT.urdf", help="the URDF the model was imported from")
    p.add_argument(
        "--no-base",
        action="store_true",
        help="leave out calibrated_base_joint and measurement_frame (the placement goes to OUT_base.csv, "
        "as when --base is not the root)",
    )
    p.add_argument("--base", metavar="LINK", help="base link (default: from the model file's urdf line)")
    p.add_argument("--tip", metavar="LINK", help="tip link (default: from the model file's urdf line)")
    p.add_argument("--out", required=True, metavar="CALIBRATED.urdf", help="URDF file to write")
    p.set_defaults(func=_cmd_export_urdf)


def _register_import_dh(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "import-dh",
        help="a Denavit-Hartenberg table as a model file",
        description="Write a DH table (CSV: a_mm, alpha_deg, d_mm, theta_offset_deg, type) as a "
        "model file with a base transform and the tool point identified.",
    )
    p.add_argument("table", help="DH table CSV, one row per joint from base to tool")
    p.add_argument(
        "--convention",
        required=True,
        choices=["standard", "modified"],
        help="standard: Rz(theta) Tz(d) Tx(a) Rx(alpha); modified (Craig): Rx(alpha) Tx(a) Rz(theta) Tz(d)",
    )
    p.add_argument(
        "--identify",
        default="dh",
        choices=["dh", "joint-offsets"],
        help="dh: all four per joint plus Hayati's beta for parallel axes (default); "
        "joint-offsets: theta (d for prismatic joints) only",
    )
    p.add_argument("--frames", metavar="FRAMES.csv", help="base and tool start values (TABLE_frames.csv of export-dh)")
    _common_import(p)
    p.set_defaults(func=_cmd_import_dh)


def _register_export_dh(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export-dh",
        help="a model as a Denavit-Hartenberg table",
        description="Write the model's joint axes as a DH table (import-dh's columns) and "
        "TABLE_frames.csv (base transform and tool, which a DH table cannot hold). "
        "A joint whose axis is nearly parallel to the previous one is an error.",
    )
    _common_export(p)
    p.add_argument(
        "--convention",
        required=True,
        choices=["standard", "modified"],
        help="standard: Rz(theta) Tz(d) Tx(a) Rx(alpha); modified (Craig): Rx(alpha) Tx(a) Rz(theta) Tz(d)",
    )
    p.add_argument(
        "--base-block",
        type=int,
        metavar="N",
        help="leading elements forming the base transform (default: from the model file, else 0)",
    )
    p.add_argument("--out", required=True, metavar="TABLE.csv", help="DH table CSV to write")
    p.set_defaults(func=_cmd_export_dh)


def _register_upgrade_model(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "upgrade-model",
        help="rewrite a model file as version 2",
        description="Write MODEL as a version-2 model file (README, 'Model file'): the same "
        "elements, names and values (17 significant digits), comments kept, with "
        "block lines. A version-1 file's names do not change.",
    )
    p.add_argument("model", help="model file (version 1 or 2)")
    p.add_argument("--out", required=True, metavar="MODEL.txt", help="model file to write")
    p.set_defaults(func=_cmd_upgrade_model)
