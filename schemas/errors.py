"""The one error type every stage raises for input a user can fix.

A command line turns a :class:`UserError` into one line, ``error: MESSAGE`` on stderr, and exit
code 2 (``schemas.cli.user_errors``); any other exception is a bug and is reported as one, with its
traceback. The message names what is wrong and where (file, line or JSON path, field), so it
stands alone. Stage error types subclass it beside the builtin they were before (``ValueError``,
``RuntimeError``), so code that catches those keeps working.
"""

from __future__ import annotations

__all__ = ["UserError", "MissingExtra", "DIST_NAME"]

# The distribution name users install; an optional feature's error names its extra with it.
DIST_NAME = "umi-pipeline"


class UserError(Exception):
    """Bad input or usage: a missing or malformed file, an unknown name, an impossible option."""


class MissingExtra(UserError):
    """An optional feature whose packages are not installed; says which extra brings them."""

    def __init__(self, feature: str, extra: str, missing: str):
        self.feature, self.extra, self.missing = feature, extra, missing
        super().__init__(
            f"{feature} needs {missing}, which is not installed: pip install '{DIST_NAME}[{extra}]'"
        )
