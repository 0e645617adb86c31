"""What every subcommand shares: the one-line error and the result printer."""

from __future__ import annotations

import json
import sys


def fail(msg: str) -> int:
    """Say ``omnisurface: error: MSG`` on stderr; the exit status for a refused input (2)."""
    print(f"omnisurface: error: {msg}", file=sys.stderr)
    return 2


def print_result(res: dict, as_json: bool, width: int = 20) -> None:
    """One JSON object on stdout, or one ``key value`` line per field."""
    if as_json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:{width}s} {v}")
