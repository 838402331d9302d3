"""Where every benchmark's Markdown report goes: stdout, and the file named by --out."""

from __future__ import annotations

import os
from pathlib import Path


def write_report(text: str, out: str | Path) -> Path:
    """Write `text` (newline-terminated) to `out`, creating its folder; atomic (temp + rename)."""
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text if text.endswith("\n") else text + "\n")
    os.replace(tmp, path)  # a killed benchmark never leaves a half-written table
    return path


def emit(text: str, out: str | Path | None) -> None:
    """Print a report, and write it to `out` as well unless `out` is None."""
    print(text)
    if out is not None:
        write_report(text, out)
