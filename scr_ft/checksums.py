"""`checksums.sha256`: one `sha256sum`-format line per file of a folder (`sha256sum -c` reads it).

The sealed-folder rule of `fs` (`listing`, `sealed_problems`) in the format `sha256sum` reads."""

from __future__ import annotations

from pathlib import Path

from .fs import listing, sealed_problems, write_bytes_atomic

CHECKSUM_FILE = "checksums.sha256"


def _files(folder: Path) -> list[str]:
    return sorted(rel for p in folder.rglob("*")
                  if p.is_file() and (rel := p.relative_to(folder).as_posix()) != CHECKSUM_FILE)


def write_checksums(folder: str | Path) -> Path:
    """Hash every file under `folder` (except the checksum file itself) into `checksums.sha256`."""
    folder = Path(folder)
    lines = [f"{entry['sha256']}  {rel}\n" for rel, entry in listing(folder, skip=[CHECKSUM_FILE]).items()]
    out = folder / CHECKSUM_FILE
    write_bytes_atomic(out, "".join(lines).encode())
    return out


def verify_checksums(folder: str | Path) -> list[str]:
    """Problems found, one line each naming the file; an empty list means the folder is intact."""
    folder = Path(folder)
    listed = folder / CHECKSUM_FILE
    if not listed.is_file():
        return [f"{listed}: missing (not an scr-ft export, or written by an interrupted export)"]
    expected: dict[str, dict[str, str]] = {}
    for n, line in enumerate(listed.read_text().splitlines(), 1):
        digest, sep, rel = line.partition("  ")
        if not sep or len(digest) != 64:
            return [f"{listed}:{n}: malformed line {line!r}"]
        expected[rel] = {"sha256": digest}
    return sealed_problems(folder, expected, CHECKSUM_FILE, extra=_files(folder))
