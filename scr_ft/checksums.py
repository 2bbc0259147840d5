"""`checksums.sha256`: one `sha256sum`-format line per file of a folder (`sha256sum -c` reads it)."""

from __future__ import annotations

from pathlib import Path

from .fs import PathEscape, inside, sha256_file

CHECKSUM_FILE = "checksums.sha256"


def _files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.is_file() and p.name != CHECKSUM_FILE)


def write_checksums(folder: str | Path) -> Path:
    """Hash every file under `folder` (except the checksum file itself) into `checksums.sha256`."""
    folder = Path(folder)
    lines = [f"{sha256_file(folder / rel)}  {rel}\n" for rel in _files(folder)]
    out = folder / CHECKSUM_FILE
    out.write_text("".join(lines))
    return out


def verify_checksums(folder: str | Path) -> list[str]:
    """Problems found, one line each naming the file; an empty list means the folder is intact."""
    folder = Path(folder)
    listing = folder / CHECKSUM_FILE
    if not listing.is_file():
        return [f"{listing}: missing (not an scr-ft export, or written by an interrupted export)"]
    expected: dict[str, str] = {}
    for n, line in enumerate(listing.read_text().splitlines(), 1):
        digest, sep, rel = line.partition("  ")
        if not sep or len(digest) != 64:
            return [f"{listing}:{n}: malformed line {line!r}"]
        expected[rel] = digest
    problems = []
    for rel, digest in expected.items():
        try:
            path = Path(inside(folder, rel, real=True))  # a listing is data: it never names a file outside the folder
        except PathEscape as e:
            problems.append(f"{CHECKSUM_FILE}: {e}")
            continue
        if not path.is_file():
            problems.append(f"{rel}: missing")
        elif sha256_file(path) != digest:
            problems.append(f"{rel}: sha256 differs from {CHECKSUM_FILE} (file changed or corrupted)")
    problems += [f"{rel}: not listed in {CHECKSUM_FILE} (file added after export)"
                 for rel in _files(folder) if rel not in expected]
    return problems
