"""``python -m cellguard.warmup``: the numba warm-up, now ``cellguard.core.warmup``.

A shim kept on purpose: deploy/README.md documents this module path as the command a cell PC runs
once after installing (and deploy/Dockerfile and ``make setup`` run it), so the command stays.
"""

import sys

from cellguard.core.warmup import main

if __name__ == "__main__":
    sys.exit(main())
