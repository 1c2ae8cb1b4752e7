"""User-facing errors: one clear line, exit code 2, no traceback."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import NoReturn

EXIT_BAD_INPUT = 2


class UserError(Exception):
    """A mistake the user can fix (bad file, bad flag, unreachable port). The message is the fix."""


def fail(message: str) -> NoReturn:
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(EXIT_BAD_INPUT)


def run_cli(main: Callable[[], int | None]) -> NoReturn:
    """Run a console entry point, turning UserError into one line on stderr and exit code 2."""
    try:
        code = main()
    except UserError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    raise SystemExit(code or 0)
