"""The README and docs/*.md name only commands and flags that exist, and their links resolve."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from scr_ft.commands.main import build_parser

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
GLOBAL_FLAGS = {"--help", "--version", "--verbose"}
# scr-ft as the docs run it: on the PATH, from .venv, or from the lerobot env (.venv-lerobot)
COMMAND = re.compile(r"(?:^|[\s(\"'])(?:\.venv(?:-lerobot)?/bin/)?scr-ft\s+(?:--verbose\s+)?([a-z][a-z0-9-]*)")
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9_-]*")
SEPARATOR = re.compile(r"&&|;|(?<!\\)\||\s#\s|^#\s")


def _commands() -> dict[str, set[str]]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return {name: set(p._option_string_actions) | GLOBAL_FLAGS for name, p in sub.choices.items()}


def _code(text: str) -> list[str]:
    """Shell-like pieces of a page: every command of a fenced block (lines ending in a backslash
    joined to the next, as the shell reads them), every inline code span."""
    pieces, fenced, held = [], False, ""
    for line in text.splitlines():
        if line.startswith("```"):
            fenced, held = not fenced, ""
            continue
        if fenced:
            if line.endswith("\\"):
                held += line[:-1].rstrip() + " "
                continue
            pieces.append(held + line.strip() if held else line)
            held = ""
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


# Documented commands no test passes to `scr-ft` with all their flags: the test file that runs the
# same thing (through the function the command calls, or at toy size), and a string that file must
# hold. A command the docs add must be run by a test (cli([...]) with its flags) or be listed here.
RUN_ELSEWHERE: dict[str, tuple[str, str]] = {
    "scr-ft probe MODEL [--quick \\| --protocol small]": ("tests/probe/test_bc_batched.py", '"small"'),
    "scr-ft probe exports/scr-ft-v1 --protocol small --encoder scr,random,pixels,blind,state":
        ("tests/probe/test_reference_kinds.py", "blind"),
    "scr-ft probe MODEL --protocol small --encoder scr,random,pixels,blind,state":
        ("tests/probe/test_reference_kinds.py", "blind"),
    "scr-ft tiny-model": ("tests/conftest.py", "build_tiny_pipeline"),
    "scr-ft tiny-model demo/tiny": ("tests/conftest.py", "build_tiny_pipeline"),
    # the paper's full-size run needs its data and 2 GPUs: the same config file and --gpus 2 at toy size
    "scr-ft train --config jobs/train_paper.yaml --data manifests/scr_ft_mix --output-dir runs/scr_ft --gpus 2":
        ("tests/train/test_jobs.py", "train_paper.yaml"),
    "scr-ft train --config jobs/train_paper.yaml --data manifests/scr_ft_mix --output-dir runs/scr_ft --gpus 2 "
    "--resume latest": ("tests/train/test_ddp_resume.py", "resume"),
    "scr-ft build-dataset RECIPE.yaml --out manifests/x --executor ray --workers 16":
        ("tests/executors/test_executors.py", "test_ray_executor_gives_the_local_shards"),
    "scr-ft build-dataset RECIPE.yaml --out s3://bucket/x --executor ray --ray-address auto":
        ("tests/executors/test_executors.py", "test_ray_executor_gives_the_local_shards"),
    "scr-ft build-dataset ... --retry-failed": ("tests/pipeline/test_reliability.py", "retry_failed"),
    "scr-ft compare RESULTS... [--baseline LABEL] [--out DIR]": ("tests/probe/test_compare.py", "baseline"),
    "scr-ft reproduce --mini OUT --resume": ("tests/probe/test_reproduce_mini.py", "resume=True"),
    "scr-ft probe TINY --suite metaworld --quick --encoder scr,state --cpu-threads 1":
        ("tests/probe/test_metaworld.py", '"--cpu-threads", "1"'),
    "scr-ft probe exports/scr-ft-v1 --suite metaworld --encoder scr,sd-vae,random --cameras top_cap2,corner":
        ("tests/probe/test_metaworld.py", "cameras"),
    "scr-ft train ... --probe-every N": ("tests/probe/test_train_hook.py", "probe_every"),
    # several MODELs / --unet checkpoints: the labels through encoder_specs, the units at toy size with state,pixels
    "scr-ft probe BASE --unet runs/x/checkpoint-500/unet_ema runs/x/checkpoint-1000/unet_ema --encoder "
    "scr,random,pixels,state --protocol small --out probes/ckpts --executor local --workers 2":
        ("tests/probe/test_probe_units.py", "test_several_models_and_checkpoints_are_one_encoder_each"),
}


def _test_invocations() -> list[tuple[str, set[str]]]:
    """(command, flags) of every literal argument list in tests/ that starts with a command name
    (what `cli([...])`, `main([...])` and subprocess calls of `scr-ft` are given)."""
    import ast

    commands = set(_commands())
    found = []
    for path in (ROOT / "tests").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.List, ast.Tuple)):
                words = [e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
                if words and words[0] == "scr-ft":
                    words = words[1:]
                if words and words[0] in commands:
                    found.append((words[0], {w.split("=")[0] for w in words if w.startswith("--")}))
    return found


def test_every_documented_command_is_run_by_a_test():
    runs, problems, listed = _test_invocations(), [], set()
    for page in DOCS:
        for piece in _code(page.read_text()):
            for segment in SEPARATOR.split(piece):
                m = COMMAND.search(segment)
                if m is None:
                    continue
                cmd, flags, text = m.group(1), set(FLAG.findall(segment[m.end():])), segment.strip()
                if any(c == cmd and flags <= f for c, f in runs):
                    continue
                if text in RUN_ELSEWHERE:
                    listed.add(text)
                    path, marker = RUN_ELSEWHERE[text]
                    if marker not in (ROOT / path).read_text():
                        problems.append(f"{page.relative_to(ROOT)}: {text!r}: {path} no longer holds {marker!r}")
                    continue
                problems.append(f"{page.relative_to(ROOT)}: no test runs {text!r} (cli([...]) with its flags, "
                                "or an entry in RUN_ELSEWHERE)")
    problems += [f"RUN_ELSEWHERE: {t!r} is not in the docs any more (or a test now runs it)"
                 for t in set(RUN_ELSEWHERE) - listed]
    assert not problems, "\n".join(problems)
