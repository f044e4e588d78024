#!/usr/bin/env python3
"""Train APPO on the point robot in a maze with holes: ``python train.py --help``."""

import sys

from brax_safe.__main__ import main

if __name__ == "__main__":
    sys.exit(main())
