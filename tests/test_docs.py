"""The README stays short, every link of the README and the documentation pages resolves, the CLI reference
follows the command, and the site builds in strict mode."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import unicodedata
from pathlib import Path
from types import ModuleType

import click
import pytest
from click.testing import CliRunner

from gsc_replay.cli import main
from tests.conftest import REPO

README = REPO / "README.md"
DOCS = REPO / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "hooks" not in p.parts)
README_LIMIT = 250

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~).*?^\1\s*$", re.M | re.S)
CODE_SPAN = re.compile(r"`[^`\n]*`")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$", re.M)


def hook(name: str) -> ModuleType:
    """A MkDocs hook module of docs/hooks/, imported from its file."""
    spec = importlib.util.spec_from_file_location(f"docs_hook_{name}", DOCS / "hooks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def prose(text: str) -> str:
    """Markdown without its code blocks and code spans, where a bracket is not a link."""
    return CODE_SPAN.sub("", FENCE.sub("", text))


def slug(heading: str) -> str:
    """The anchor MkDocs (Python-Markdown's toc) gives a heading: its text without markup, lower case, punctuation
    dropped, runs of spaces and hyphens made one hyphen."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "").replace("*", "")
    text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def anchors(page: Path) -> set[str]:
    """Every heading anchor of a page (a repeated heading's later copies get _1, _2, ... as in MkDocs)."""
    seen: dict[str, int] = {}
    out = set()
    for _, text in HEADING.findall(FENCE.sub("", page.read_text())):
        s = slug(text)
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}_{n}")
    return out


def links(page: Path) -> list[str]:
    return [t for t in LINK.findall(prose(page.read_text())) if not re.match(r"^[a-z][a-z0-9+.-]*:", t)]


def test_readme_is_short():
    n = len(README.read_text().splitlines())
    assert n <= README_LIMIT, f"README.md has {n} lines; the limit is {README_LIMIT}: move the detail into docs/"


@pytest.mark.parametrize("page", [README, *PAGES], ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_resolves(page):
    """A relative link names an existing file, and an anchor names a heading of its page."""
    broken = []
    for target in links(page):
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no file {dest}")
            continue
        if anchor and dest.suffix == ".md":
            known = anchors(dest)
            if dest == DOCS / "cli.md":  # the help sections are generated at build time: gsc-replay-VERB-SUBVERB
                known |= {anchor} if re.fullmatch(r"gsc-replay(-[a-z]+)*", anchor) else set()
            if anchor not in known:
                broken.append(f"{target}: {dest.name} has no heading with the anchor #{anchor}")
    assert not broken, f"{page.relative_to(REPO)}: " + "; ".join(broken)


def test_docs_do_not_link_outside_the_site():
    """A page of the site links only to pages and images under docs/ (MkDocs cannot serve the rest of the
    repository); a repository file is named as code instead."""
    outside = [f"{p.relative_to(REPO)}: {t}" for p in PAGES for t in links(p)
               if t.split("#")[0] and DOCS not in (p.parent / t.split("#")[0]).resolve().parents]
    assert not outside, "; ".join(outside)


def _commands(group: click.Group, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = [prefix]
    for name, cmd in sorted(group.commands.items()):
        if isinstance(cmd, click.Group):
            out += _commands(cmd, (*prefix, name))
        else:
            out.append((*prefix, name))
    return out


def test_cli_reference_finds_every_verb():
    """The CLI reference hook reads the verbs from each group's `--help` exactly as the click group declares
    them, so the generated page has a section for every command; the page keeps the marker it fills."""
    cli_ref = hook("cli_reference")
    runner = CliRunner()
    found = [()]
    for path in _commands(main):
        cmd = main
        for name in path:
            cmd = cmd.commands[name]  # type: ignore[attr-defined]
        if isinstance(cmd, click.Group):
            text = runner.invoke(main, [*path, "--help"], prog_name="gsc-replay", terminal_width=80).output
            found += [(*path, name) for name in cli_ref.subcommands(text)]
    assert sorted(found) == sorted(_commands(main))
    assert cli_ref.MARKER in (DOCS / cli_ref.PAGE).read_text()


def test_readme_names_every_verb():
    readme = README.read_text()
    missing = [v for v in main.commands if f"| `gsc-replay {v}" not in readme]
    assert not missing, f"the README's command table lacks {missing}"


def test_readme_demo_is_what_inspect_prints(monkeypatch):
    """The README's demo shows `gsc-replay inspect` of a bundled episode as it prints it today."""
    monkeypatch.chdir(REPO)
    log = "datasets/default/push_pull_seed0.mcap"
    result = CliRunner().invoke(main, ["inspect", log], prog_name="gsc-replay")
    assert result.exit_code == 0, result.output
    assert f"$ .venv/bin/gsc-replay inspect {log}\n{result.output}$ " in README.read_text()


def test_every_decision_record_has_its_sections():
    records = sorted((DOCS / "decisions").glob("[0-9][0-9][0-9][0-9]-*.md"))
    ids = [p.name[:4] for p in records]
    assert ids == sorted(set(ids)), "two decision records share an id"
    for p in records:
        text = p.read_text()
        assert text.startswith(f"# {p.name[:4]} "), f"{p.name}: the title starts with the record's id"
        if p.name >= "0002":  # the notebook's entries; 0001 is the portable-numerics record
            heads = [h for _, h in HEADING.findall(text)]
            for section in ("Context", "Decision", "Consequences"):
                assert section in heads, f"{p.name} has no '## {section}' section"
            assert any(h.startswith("Validation") for h in heads), f"{p.name} has no validation section"
    index = (DOCS / "decisions" / "index.md").read_text()
    for p in records:
        assert f"]({p.name})" in index, f"docs/decisions/index.md does not list {p.name}"


def test_every_notebook_entry_the_code_cites_is_mapped():
    """The code's comments cite the former lab notebook's entries by name (docs/notebook.md, 'NAME'); the
    notebook page maps each name to its decision record."""
    notebook = (DOCS / "notebook.md").read_text()
    cited = set()
    for folder in ("gsc_replay", "recorders", "benchmarks"):
        for src in (REPO / folder).rglob("*.py"):
            text = re.sub(r"\s*\n\s*(#\s*)?", " ", src.read_text())  # a comment's lines joined
            cited |= {m.rstrip(" .") for m in re.findall(r"docs/notebook\.md, ['\"]([^'\"]+)", text)}
    missing = sorted(name for name in cited if name not in notebook)
    assert not missing, f"docs/notebook.md does not name {missing}"


def test_site_builds_in_strict_mode(tmp_path):
    """`mkdocs build --strict`: no warning, no broken link or anchor, every page in the nav, the CLI reference
    generated from the installed command."""
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None:
        pytest.skip("mkdocs-material is not installed (the `docs` extra)")
    site = tmp_path / "site"
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)], cwd=REPO,
                          capture_output=True, text=True, timeout=540, check=False,
                          env=dict(os.environ, NO_MKDOCS_2_WARNING="1"))
    assert done.returncode == 0, done.stderr[-4000:]
    cli = (site / "cli.html").read_text()
    for path in _commands(main):
        assert f"$ {' '.join(('gsc-replay', *path))} --help" in cli
