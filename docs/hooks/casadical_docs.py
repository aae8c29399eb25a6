"""MkDocs hook: the generated parts of the site, built from the code and the committed data at build time.

A page asks for a generated block with an HTML comment on a line of its own:

- ``<!-- casadical:cli -->``: every command and option of ``casadical.cli.build_parser()``;
- ``<!-- casadical:outputs -->``: every output file of the commands below and each column with its unit,
  from a real run on the built-in PUMA data (``docs/reference/columns.toml`` says what a column means);
- ``<!-- casadical:claims -->``: ``results/claims.csv`` as a table;
- ``<!-- casadical:readme SECTION -->``: a section of the README (one source for the model file grammar).

Nothing here is hand-copied, so the reference cannot drift from the code.
"""

from __future__ import annotations

import argparse
import csv
import fnmatch
import functools
import importlib
import io
import os
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MARKER = re.compile(r"^<!-- casadical:(\w[\w-]*)(?: (.*?))? -->$", re.M)

#: unit of a column from its name's suffix (the project's convention: every column says its unit)
SUFFIX_UNITS = (
    ("_mm2", "mm²"),
    ("_mm", "mm"),
    ("_deg", "deg"),
    ("_rad", "rad"),
    ("_s", "s"),
    ("_1", "1"),
    ("_bytes", "bytes"),
    ("_mib", "MiB"),
)


def _cell(text: str) -> str:
    """One Markdown table cell: no newlines, no pipes."""
    return " ".join(str(text).split()).replace("|", "\\|")


# --- CLI ----------------------------------------------------------------------------------------------


def _help(action: argparse.Action, formatter: argparse.HelpFormatter) -> str:
    text = formatter._get_help_string(action) if action.help else ""
    params = dict(vars(action), prog="casadical")
    try:
        return text % params
    except (KeyError, TypeError, ValueError):
        return text


#: flags every command has (listed once, under `casadical`)
GLOBAL_FLAGS = {"-h", "--help", "--version", "-q", "--quiet", "-v", "--verbose", "--json", "--config"}


def _option_rows(parser: argparse.ArgumentParser, skip_global: bool = False) -> list[str]:
    fmt = parser.formatter_class(prog=parser.prog)
    rows = ["| argument | help |", "|---|---|"]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) or action.help == argparse.SUPPRESS:
            continue
        if skip_global and set(action.option_strings) & GLOBAL_FLAGS:
            continue
        if action.option_strings:
            metavar = fmt._format_args(action, action.dest.upper()) if action.nargs != 0 else ""
            name = ", ".join(f"`{o}{' ' + metavar if metavar else ''}`" for o in action.option_strings)
        else:
            name = f"`{action.metavar or action.dest}`"
        rows.append(f"| {name} | {_cell(_help(action, fmt))} |")
    return rows


def cli_reference() -> str:
    """Markdown for every command of the ``casadical`` parser."""
    from casadical.cli import build_parser

    ap = build_parser()
    sub = ap._defaults["_subparsers"]
    helps = {a.dest: a.help for a in sub._choices_actions}
    out = [
        "## `casadical`",
        "",
        _cell(ap.description),
        "",
        "```text",
        ap.format_usage().strip(),
        "```",
        "",
        "The global flags below work before or after every command.",
        "",
        *_option_rows(ap),
        "",
    ]
    for name, p in sub.choices.items():
        out += [f"## `casadical {name}`", "", f"*{_cell(helps.get(name, ''))}*", ""]
        if p.description:
            out += [_cell(p.description), ""]
        out += ["```text", p.format_usage().strip(), "```", "", *_option_rows(p, skip_global=True), ""]
    return "\n".join(out)


# --- output files -------------------------------------------------------------------------------------

#: the commands whose files the reference lists, run on the built-in PUMA data (args relative to the repo)
OUTPUT_RUNS = {
    "calibrate": [
        "calibrate",
        "problems/puma560/model.txt",
        "problems/puma560/calibration.csv",
        "--validate",
        "problems/puma560/validation.csv",
        "--no-figures",
        "--out",
        "{out}",
    ],
    "calibrate (pose data, σ given)": [
        "calibrate",
        "problems/puma560/model_orientation.txt",
        "problems/puma560/calibration.csv",
        "--sigma-pos",
        "0.1",
        "--sigma-rot",
        "0.1",
        "--no-figures",
        "--out",
        "{out}",
    ],
    "fk": ["fk", "problems/puma560/model.txt", "problems/puma560/validation.csv", "--out", "{out}/fk.csv"],
    "design": [
        "design",
        "problems/puma560/model.txt",
        "problems/puma560/validation.csv",
        "-k",
        "12",
        "--out",
        "{out}/design.csv",
    ],
    "compensate": [
        "compensate",
        "problems/puma560/model.txt",
        "problems/puma560/validation.csv",
        "--nominal",
        "problems/puma560/model.txt",
        "--no-figures",
        "--out",
        "{out}",
    ],
    "calibrate-many": ["calibrate-many", "{out}/manifest.csv", "--jobs", "1", "--no-progress", "--out", "{out}/fleet"],
}
#: the fleet manifest of the calibrate-many run (paths relative to the manifest, which sits in the run's folder)
MANIFEST = (
    "robot_id,model,calibration,validation,method,options\n"
    "r01,{repo}/problems/puma560/model.txt,{repo}/problems/puma560/calibration.csv,"
    "{repo}/problems/puma560/validation.csv,,\n"
)


def lookup(docs: dict, file: str, column: str) -> dict | None:
    """A column's entry in columns.toml: the file's own table, then [common]; keys may be glob patterns."""
    for table in (docs.get(file, {}), docs.get("common", {})):
        if column in table:
            return table[column]
        for key, meta in table.items():
            if any(ch in key for ch in "*?[") and fnmatch.fnmatchcase(column, key):
                return meta
    return None


def unit_of(column: str, meta: dict) -> str:
    """A column's unit: stated in columns.toml, else read off its suffix; '—' for labels and flags."""
    if "unit" in meta:
        return meta["unit"]
    for suffix, unit in SUFFIX_UNITS:
        if column.endswith(suffix):
            return unit
    return "—"


@functools.lru_cache(maxsize=1)
def column_docs() -> dict[str, dict]:
    """``docs/reference/columns.toml``: file name → column → {meaning[, unit]}."""
    with open(ROOT / "docs" / "reference" / "columns.toml", "rb") as f:
        return tomllib.load(f)


@functools.lru_cache(maxsize=1)
def output_files() -> dict[str, dict[str, list[str]]]:
    """Run each command of :data:`OUTPUT_RUNS` into a temporary folder: {command: {file: [columns]}}."""
    found: dict[str, dict[str, list[str]]] = {}
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory() as tmp:
        for label, argv in OUTPUT_RUNS.items():
            out = Path(tmp) / re.sub(r"\W+", "_", label)
            args = [a.replace("{out}", str(out)) for a in argv]
            if argv[0] not in ("calibrate", "compensate"):  # these make their own folder
                out.mkdir(parents=True)
            if argv[0] == "calibrate-many":
                (out / "manifest.csv").write_text(MANIFEST.format(repo=ROOT))
            proc = subprocess.run(
                [sys.executable, "-m", "casadical", "-q", *args],
                cwd=ROOT,
                env=env,
                capture_output=True,
                text=True,
                timeout=600,
            )
            if proc.returncode != 0:
                raise RuntimeError(f"docs: `casadical {' '.join(args)}` failed:\n{proc.stderr[-2000:]}")
            files = {}
            for p in sorted(out.rglob("*.csv")):
                if p.name == "manifest.csv" or (argv[0] == "calibrate-many" and p.parent != out / "fleet"):
                    continue  # the input, and the robot folders (the same files as calibrate's)
                with open(p, newline="", encoding="utf-8") as f:
                    files[p.name] = next(csv.reader(f))
            found[label] = files
    return found


def outputs_reference() -> str:
    """Markdown tables: every file the commands write, and each column with its unit and meaning.

    Runs of one command are merged; a column that only some runs write is marked with the run's label.
    """
    docs = column_docs()
    merged: dict[str, dict[str, dict[str, list[str]]]] = {}
    for label, files in output_files().items():
        command = label.split(" (")[0]
        for name, columns in files.items():
            cols = merged.setdefault(command, {}).setdefault(name, {})
            for c in columns:
                cols.setdefault(c, []).append(label)
    out = []
    for command, files in merged.items():
        labels = [lb for lb in output_files() if lb.split(" (")[0] == command]
        out += [f"## `casadical {command}`", ""]
        for name, columns in files.items():
            out += [
                f"### `{name}`",
                "",
                _cell(docs.get(name, {}).get("_file", {}).get("meaning", "")),
                "",
                "| column | unit | meaning |",
                "|---|---|---|",
            ]
            for c, seen in columns.items():
                m = lookup(docs, name, c) or {}
                only = f" *(only in {', '.join(seen)})*" if len(seen) < len(labels) else ""
                text = m.get("meaning", "**undocumented**") + only
                out.append(f"| `{c}` | {unit_of(c, m)} | {_cell(text)} |")
            out.append("")
    return "\n".join(out)


def undocumented_columns() -> list[str]:
    """``file:column`` for every written column without a meaning in columns.toml (the coverage test)."""
    docs = column_docs()
    return sorted(
        {
            f"{name}:{c}"
            for files in output_files().values()
            for name, cols in files.items()
            for c in cols
            if lookup(docs, name, c) is None
        }
    )


# --- claims and README sections -----------------------------------------------------------------------


def claims_table() -> str:
    """``results/claims.csv`` rendered as one table."""
    with open(ROOT / "results" / "claims.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    cols = ["claim_id", "section", "claim", "thesis", "ours", "verdict"]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(_cell(r.get(c, "")) for c in cols) + " |")
    return "\n".join(out)


def readme_section(title: str) -> str:
    """The README's section headed ``title`` (any level), without its heading, headings demoted by one."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    m = re.search(rf"^(#+) {re.escape(title)}\s*$", text, re.M)
    if not m:
        raise RuntimeError(f"docs: README.md has no section '{title}'")
    level = len(m.group(1))
    rest = text[m.end() :]
    end = re.search(rf"^#{{1,{level}}} ", rest, re.M)
    body = rest[: end.start()] if end else rest
    return re.sub(r"^(#+) ", lambda h: "#" + h.group(1) + " ", body.strip(), flags=re.M)


def api_reference() -> str:
    """One mkdocstrings block per public name of ``casadical`` (``__all__``), grouped by the module defining it."""
    import casadical

    out = []
    for mod, names in casadical._LAZY.items():
        public = [n for n in names if n in casadical.__all__]
        if not public:
            continue
        first = (importlib.import_module(f"casadical.{mod}").__doc__ or "").strip().split("\n\n")[0]
        out += [f"## `casadical.{mod}`", "", _cell(first), ""]
        out += [f"::: casadical.{mod}.{n}\n    options:\n      heading_level: 3\n" for n in public]
    return "\n".join(out)


GENERATORS = {
    "api": lambda arg: api_reference(),
    "cli": lambda arg: cli_reference(),
    "outputs": lambda arg: outputs_reference(),
    "claims": lambda arg: claims_table(),
    "readme": readme_section,
}


def expand(markdown: str) -> str:
    """Replace every marker line of ``markdown`` with its generated block."""

    def one(m: re.Match) -> str:
        kind, arg = m.group(1), m.group(2)
        if kind not in GENERATORS:
            raise RuntimeError(f"docs: unknown generated block '{kind}'")
        return GENERATORS[kind](arg)

    return MARKER.sub(one, markdown)


def on_page_markdown(markdown: str, page, config, files) -> str:  # noqa: D103 - MkDocs hook
    if "<!-- casadical:" not in markdown:
        return markdown
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return expand(markdown)


if __name__ == "__main__":  # print a generated block: python docs/hooks/casadical_docs.py cli
    sys.path.insert(0, str(ROOT))
    buf = io.StringIO()
    print(GENERATORS[sys.argv[1]](" ".join(sys.argv[2:]) or None), file=buf)
    sys.stdout.write(buf.getvalue())
