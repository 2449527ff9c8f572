"""Regenerate (default) or ``--check`` the shipped schema files from spray_hil.state."""

from __future__ import annotations

import sys
from pathlib import Path

from spray_hil.schemas import SCHEMA_FILES, generate_schemas, render


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    check = "--check" in args
    here = Path(__file__).parent
    stale = []
    for name, schema in generate_schemas().items():
        path = here / SCHEMA_FILES[name][1]
        text = render(schema)
        if path.exists() and path.read_text(encoding="utf-8") == text:
            continue
        stale.append(path.name)
        if not check:
            path.write_text(text, encoding="utf-8")
    if check and stale:
        print(f"stale schema files: {', '.join(stale)}; run python -m spray_hil.schemas")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
