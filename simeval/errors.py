"""The error type for bad input that the user can fix: the CLI prints it as one line and exits 2."""
from __future__ import annotations


class UserError(Exception):
    """Bad input (a missing path, an unknown name, a mismatched checkpoint). The message says what to do."""
