"""``python -m brax_safe``: the same command as ``train.py`` and ``brax-safe-train``."""

import sys

from brax_safe.cli import main

if __name__ == "__main__":
    sys.exit(main())
