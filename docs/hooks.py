"""MkDocs hooks of the documentation site (mkdocs.yml): the pages where the repository has them.

``on_files`` lays the site out as the repository is: README.md at the root (the home page, as MkDocs
makes any README.md), docs/*.md under docs/, and every repository file a page links to (the result
plots) at its own path. So the relative links of README.md and docs/ work on the site as they do on
GitHub, with no file moved or copied and no link rewritten.

``on_page_markdown`` fails the build (a warning, which ``mkdocs build --strict`` makes an error) where an
object an API page documents (``::: name``), or one of its public functions and classes, has no
docstring; and it puts the table of TD3Config's fields (from ``td3.agent.config.field_help``, as
``td3 train --help`` lists them) where a page holds the marker ``FIELDS``; and it starts a list after a
paragraph line as GitHub does (``_open_lists``).
"""

from __future__ import annotations

import functools
import logging
import posixpath
import re
from pathlib import Path

import griffe
from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files
from mkdocs.structure.pages import Page

log = logging.getLogger("mkdocs.hooks.td3")

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)\s]*)?\)")  # the target of a markdown link or image
DOCUMENTED = re.compile(r"^::: ([\w.]+)", re.MULTILINE)
LIST_ITEM = re.compile(r"^ {0,3}([-*+]|\d+[.)]) +\S")
FIELDS = "<!-- td3: TD3Config's fields -->"  # where a page gets the table of TD3Config's fields


def on_files(files: Files, config: MkDocsConfig) -> Files:
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    docs_dir = Path(config.docs_dir).resolve()
    # The theme's assets stay; docs_dir's own files go (its pages come back at their repository paths).
    kept = [
        f
        for f in files
        if f.abs_src_path is None or not Path(f.abs_src_path).resolve().is_relative_to(docs_dir)
    ]
    site = Files([*kept, *(File.generated(config, _uri(p), abs_src_path=str(p)) for p in pages)])
    for page in pages:  # the repository files the pages link to, at their own paths
        for target in LINK.findall(page.read_text(encoding="utf-8")):
            if "://" in target or target.startswith("mailto:"):
                continue
            uri = posixpath.normpath(posixpath.join(posixpath.dirname(_uri(page)), target))
            path = ROOT / uri
            if not uri.startswith("..") and path.is_file() and site.get_file_from_path(uri) is None:
                site.append(File.generated(config, uri, abs_src_path=str(path)))
    return site


def _uri(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def on_page_markdown(markdown: str, page: Page, config: MkDocsConfig, files: Files) -> str:
    for name in DOCUMENTED.findall(markdown):
        for missing in _undocumented(name):
            log.warning(f"{page.file.src_uri}: {missing} has no docstring")
    if FIELDS in markdown:
        markdown = markdown.replace(FIELDS, _fields_table())
    return _open_lists(markdown)


def _open_lists(markdown: str) -> str:
    """A blank line before each list that follows a paragraph line directly: GitHub starts a list there,
    Python-Markdown only after a blank line (it would run the items into the paragraph)."""
    lines, fenced = [], False
    for line in markdown.split("\n"):
        if line.lstrip().startswith(("```", "~~~")):
            fenced = not fenced
        elif not fenced and LIST_ITEM.match(line) and lines and lines[-1].strip():
            before = lines[-1]
            if not LIST_ITEM.match(before) and not before.startswith((" ", "\t")):
                lines.append("")
        lines.append(line)
    return "\n".join(lines)


@functools.cache
def _loader() -> griffe.GriffeLoader:
    """The package as mkdocstrings reads it: statically, from src/."""
    loader = griffe.GriffeLoader(search_paths=[str(ROOT / "src")])
    loader.load("td3")
    return loader


def _undocumented(name: str) -> list[str]:
    """``name`` and those of its public functions and classes that the API page shows, where they have no
    docstring (dataclass fields are attributes: TD3Config's are described by its fields table)."""
    obj = _loader().modules_collection[name]
    missing = [] if obj.docstring else [name]
    for member_name, member in obj.members.items():
        if member_name.startswith("_") or member.is_alias or member.kind.value not in ("function", "class"):
            continue
        if not member.docstring:
            missing.append(f"{name}.{member_name}")
    return missing


def _fields_table() -> str:
    """TD3Config's fields as a markdown table: name, default, meaning (what td3 train --help lists)."""
    from td3.agent.config import field_help

    rows = [(name, default, help.replace("|", r"\|")) for name, default, help in field_help()]
    lines = [f"| `{name}` | `{default}` | {help} |" for name, default, help in rows]
    return "\n".join(["| field | default (fujimoto) | meaning |", "|---|---|---|", *lines])
