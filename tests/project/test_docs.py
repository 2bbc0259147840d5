"""The README and docs/*.md name only commands and flags that exist, and their links resolve."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from scr_ft.commands.main import build_parser

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
GLOBAL_FLAGS = {"--help", "--version", "--verbose"}
COMMAND = re.compile(r"(?:^|[\s(\"'])(?:\.venv/bin/)?scr-ft\s+(?:--verbose\s+)?([a-z][a-z0-9-]*)")
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9_-]*")
SEPARATOR = re.compile(r"&&|;|(?<!\\)\||\s#\s|^#\s")


def _commands() -> dict[str, set[str]]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return {name: set(p._option_string_actions) | GLOBAL_FLAGS for name, p in sub.choices.items()}


def _code(text: str) -> list[str]:
    """Shell-like pieces of a page: every line of a fenced block, every inline code span."""
    pieces, fenced = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            pieces.append(line)
        else:
            pieces += re.findall(r"`([^`]+)`", line)
    return pieces


def _repo_text() -> str:
    files = [*ROOT.glob("bench/*.py"), *ROOT.glob("bench/*.sh"), *ROOT.glob("scripts/*"), *ROOT.glob("jobs/**/*"),
             ROOT / "Makefile", ROOT / ".ci" / "run"]
    return "\n".join(f.read_text(errors="replace") for f in files if f.is_file())


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_scr_ft_command_and_flag_the_docs_name_exists():
    commands, repo = _commands(), _repo_text()
    known = set().union(*commands.values())
    problems = []
    for page in DOCS:
        name = page.relative_to(ROOT)
        for piece in _code(page.read_text()):
            for segment in SEPARATOR.split(piece):
                m = COMMAND.search(segment)
                if m is not None:
                    cmd = m.group(1)
                    if cmd not in commands:
                        problems.append(f"{name}: `scr-ft {cmd}` is not a command ({segment.strip()!r})")
                        continue
                    problems += [f"{name}: `scr-ft {cmd}` has no {flag} ({segment.strip()!r})"
                                 for flag in FLAG.findall(segment[m.end():]) if flag not in commands[cmd]]
                elif segment.lstrip().startswith("--"):
                    # a flag named on its own: scr-ft's, or one the repo's bench/, scripts/ and jobs/
                    # files (and the launchers they call: pip, torchrun, accelerate, sbatch) use
                    problems += [f"{name}: {flag} is no scr-ft flag nor in bench/, scripts/, jobs/"
                                 for flag in FLAG.findall(segment)
                                 if flag not in known and flag not in repo]
    assert not problems, "\n".join(problems)


def test_relative_links_between_docs_resolve():
    problems = []
    for page in DOCS:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+:", target):
                continue  # http(s):, mailto:
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                problems.append(f"{page.relative_to(ROOT)}: link {target} -> {dest} does not exist")
            elif anchor and dest.suffix == ".md":
                slugs = {_slug(h) for h in re.findall(r"^#+ (.+)$", dest.read_text(), flags=re.MULTILINE)}
                if anchor not in slugs:
                    problems.append(f"{page.relative_to(ROOT)}: link {target}: no heading #{anchor} there")
    assert not problems, "\n".join(problems)


def test_the_readme_is_a_front_page_that_links_every_docs_page():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    assert readme.index("make demo") < readme.index("## The stages")  # the two commands come first
    for page in sorted((ROOT / "docs").glob("*.md")):
        assert f"(docs/{page.name})" in readme, f"README does not link docs/{page.name}"


@pytest.mark.parametrize("text, problem", [
    ("`scr-ft trian --data m`", "`scr-ft trian` is not a command"),
    ("```\nscr-ft train --data m --max-stepz 3\n```", "has no --max-stepz"),
    ("`--no-such-flag`", "--no-such-flag is no scr-ft flag"),
])
def test_the_doc_check_catches_what_does_not_exist(tmp_path, monkeypatch, text, problem):
    page = tmp_path / "page.md"
    page.write_text(text + "\n")
    monkeypatch.setitem(globals(), "DOCS", [page])
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    with pytest.raises(AssertionError, match=re.escape(problem)):
        test_every_scr_ft_command_and_flag_the_docs_name_exists()


def test_the_link_check_catches_a_missing_page_or_heading(tmp_path, monkeypatch):
    page = tmp_path / "page.md"
    page.write_text("# Title\n\n[a](missing.md) [b](page.md#title) [c](page.md#nowhere)\n")
    monkeypatch.setitem(globals(), "DOCS", [page])
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    with pytest.raises(AssertionError) as e:
        test_relative_links_between_docs_resolve()
    assert "link missing.md" in str(e.value) and "no heading #nowhere" in str(e.value)
    assert "#title" not in str(e.value)
