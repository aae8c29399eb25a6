"""The documentation site (docs/, mkdocs.yml): it builds strictly, its tutorials run, its reference is complete.

Tutorial pages are executed top to bottom: every ```bash block runs in ``bash -euo pipefail`` and every
```python block in one namespace per page, all in a scratch folder that sees the repository's
``problems/`` and ``scripts/``. A block right after a ``<!-- no-run -->`` line is shown, not run.
"""

from __future__ import annotations

import html
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
TUTORIALS = sorted((DOCS / "tutorials").glob("*.md"))
BLOCK = re.compile(r"^(<!-- no-run -->\n)?```(bash|python)\n(.*?)^```$", re.M | re.S)

sys.path.insert(0, str(DOCS / "hooks"))
import casadical_docs  # noqa: E402  (the build hook: the generated reference)


def _mkdocs() -> list[str]:
    """The mkdocs command; the docs extra is a test dependency in CI, where its absence is a failure."""
    try:
        import mkdocs  # noqa: F401
        import mkdocstrings  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):
            raise
        pytest.skip("mkdocs is not installed: pip install -e '.[docs]'")
    return [sys.executable, "-m", "mkdocs"]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """``mkdocs build --strict`` into a scratch folder (broken links and docstring warnings fail it)."""
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [*_mkdocs(), "build", "--strict", "--site-dir", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ, PYTHONPATH=str(REPO), MPLBACKEND="Agg"),
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out


def _text(page: Path) -> str:
    return html.unescape(re.sub(r"<[^>]+>", " ", page.read_text(encoding="utf-8")))


def test_site_builds_strict(site):
    assert (site / "index.html").is_file()
    for md in DOCS.rglob("*.md"):
        rel = md.relative_to(DOCS).with_suffix("")
        page = site / ("index.html" if rel.name == "index" and rel.parent == Path(".") else rel / "index.html")
        assert page.is_file(), f"{md} was not built"


def test_every_command_and_option_has_a_reference_entry(site):
    from casadical.cli import build_parser

    text = _text(site / "reference" / "cli" / "index.html")
    sub = build_parser()._defaults["_subparsers"]
    missing = []
    for name, p in sub.choices.items():
        if f"casadical {name}" not in text:
            missing.append(name)
        missing += [f"{name} {o}" for a in p._actions for o in a.option_strings if o not in text]
    assert not missing, f"commands/options without a reference entry: {missing}"


def test_every_public_name_has_a_reference_entry(site):
    import casadical

    page = (site / "reference" / "api" / "index.html").read_text(encoding="utf-8")
    missing = [
        n
        for n in casadical.__all__
        if 'id="casadical.' not in page or not re.search(rf'id="casadical\.\w+\.{re.escape(n)}"', page)
    ]
    assert not missing, f"public names without an API reference entry: {missing}"


def test_every_output_column_is_documented():
    missing = casadical_docs.undocumented_columns()
    assert not missing, f"output columns without a meaning in docs/reference/columns.toml: {missing}"


def test_generated_cli_reference_lists_every_command():
    text = casadical_docs.cli_reference()
    for name in ("calibrate", "calibrate-many", "import-urdf", "reproduce"):
        assert f"## `casadical {name}`" in text


def _blocks(page: Path) -> list[tuple[str, str]]:
    return [(lang, code) for skip, lang, code in BLOCK.findall(page.read_text(encoding="utf-8")) if not skip]


def test_tutorial_blocks_are_found():
    assert TUTORIALS, "no tutorials"
    for page in TUTORIALS:
        assert _blocks(page), f"{page.name} has no runnable block"


@pytest.mark.parametrize("page", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_tutorial_runs(page, tmp_path, monkeypatch):
    for name in ("problems", "scripts"):
        (tmp_path / name).symlink_to(REPO / name)
    bindir = Path(sys.executable).parent
    env = dict(os.environ, PYTHONPATH=str(REPO), MPLBACKEND="Agg", PATH=f"{bindir}{os.pathsep}{os.environ['PATH']}")
    if shutil.which("casadical", path=env["PATH"]) is None:  # an editable install has the console script
        (tmp_path / "bin").mkdir()
        shim = tmp_path / "bin" / "casadical"
        shim.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m casadical "$@"\n')
        shim.chmod(0o755)
        env["PATH"] = f"{tmp_path / 'bin'}{os.pathsep}{env['PATH']}"
    for key in ("PYTHONPATH", "MPLBACKEND", "PATH"):  # subprocesses started by a python block see the same
        monkeypatch.setenv(key, env[key])
    namespace: dict = {}
    cwd = os.getcwd()
    for i, (lang, code) in enumerate(_blocks(page), 1):
        where = f"{page.name}, block {i} ({lang})"
        if lang == "bash":
            proc = subprocess.run(
                ["bash", "-euo", "pipefail", "-c", code],
                cwd=tmp_path,
                env=env,
                capture_output=True,
                text=True,
                timeout=600,
            )
            assert proc.returncode == 0, f"{where} failed:\n{code}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
        else:
            os.chdir(tmp_path)
            try:
                exec(compile(code, where, "exec"), namespace)
            finally:
                os.chdir(cwd)
