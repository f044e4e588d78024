"""``python -m brax_safe`` and ``brax-safe-train``: the same command as ``train.py``."""

import sys


def main() -> int:
    from brax_safe import runtime

    runtime.before_jax(sys.argv[1:])  # before anything imports jax
    from brax_safe.cli import main as cli_main

    return cli_main()


if __name__ == "__main__":
    sys.exit(main())
