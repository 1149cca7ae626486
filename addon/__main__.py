"""`python -m addon ...`: the command line (addon/cli.py has it all, and its documentation)."""

from __future__ import annotations

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
