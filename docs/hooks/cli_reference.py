"""MkDocs hook: the CLI reference page (docs/cli.md) gets the help of every verb when the site is built.

It runs ``gsc-replay --help``, reads the verbs from its ``Commands:`` list (and the sub-verbs of a group such as
``dataset``), runs ``gsc-replay VERB --help`` for each and puts every text, as printed, in place of the marker
line in docs/cli.md. So the page cannot drift from the command: a new verb or option appears at the next
build. tests/test_docs.py checks the verbs it finds against the click group's own.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

PAGE = "cli.md"
MARKER = "<!-- cli-help: generated at build time from `gsc-replay VERB --help` -->"
WIDTH = "80"  # the terminal width click wraps the help to, so that the page is the same on every machine

_cache: dict[tuple[str, ...], str] = {}


def executable() -> list[str]:
    """The gsc-replay console script of the Python that runs MkDocs (the project's venv), else the one on PATH."""
    beside = Path(sys.executable).with_name("gsc-replay")
    if beside.exists():
        return [str(beside)]
    found = shutil.which("gsc-replay")
    if found is None:
        raise RuntimeError("the CLI reference needs the gsc-replay command: install the package "
                           "(pip install -e '.[docs]') in the Python that runs mkdocs")
    return [found]


def help_text(argv: tuple[str, ...]) -> str:
    """What ``gsc-replay *argv --help`` prints (stdout), run once per build."""
    if argv not in _cache:
        env = dict(os.environ, COLUMNS=WIDTH, LINES="50", NO_COLOR="1")
        done = subprocess.run([*executable(), *argv, "--help"], capture_output=True, text=True, env=env,
                              timeout=300, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"gsc-replay {' '.join(argv)} --help exited with {done.returncode}: "
                               f"{done.stderr.strip()}")
        _cache[argv] = done.stdout.rstrip() + "\n"
    return _cache[argv]


def subcommands(text: str) -> list[str]:
    """The verbs a group's help lists under ``Commands:`` (none for a plain command)."""
    lines = text.splitlines()
    if "Commands:" not in lines:
        return []
    names = []
    for line in lines[lines.index("Commands:") + 1:]:
        m = re.match(r"^  ([a-z][a-z0-9-]*)(\s|$)", line)
        if m:
            names.append(m.group(1))
        elif line and not line.startswith(" "):
            break
    return names


def commands() -> list[tuple[str, ...]]:
    """Every command path, depth first in the order the help lists them: (), ('dataset',), ('dataset', 'build'), ..."""
    out: list[tuple[str, ...]] = []

    def walk(paths: list[tuple[str, ...]]) -> None:
        with ThreadPoolExecutor(max_workers=4) as pool:
            texts = list(pool.map(help_text, paths))
        for path, text in zip(paths, texts, strict=True):
            out.append(path)
            subs = [(*path, name) for name in subcommands(text)]
            if subs:
                walk(subs)

    walk([()])
    return out


def render() -> str:
    """The generated part of the page: one section per command with its help text."""
    parts = []
    for path in commands():
        name = " ".join(("gsc-replay", *path))
        parts.append(f"## `{name}`\n\n```text\n$ {name} --help\n{help_text(path)}```\n")
    return "\n".join(parts)


def on_page_markdown(markdown: str, page: Any, **_: Any) -> str:
    """MkDocs event: fill the marker of the CLI reference page."""
    if page.file.src_uri != PAGE:
        return markdown
    if MARKER not in markdown:
        raise RuntimeError(f"docs/{PAGE} has lost its marker line {MARKER!r}")
    return markdown.replace(MARKER, render())
