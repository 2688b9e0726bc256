"""numba, when it is there: the one switch for every compiled kernel of the math.

``numba`` is the numba module, or None without it or with ``CELLGUARD_NO_NUMBA=1`` (then every
kernel runs its numpy or pure-Python version, which computes the same formulas; tests compare
both paths). ``HAVE_NUMBA`` says which.
"""

from __future__ import annotations

import os


def _load_numba():
    if os.environ.get("CELLGUARD_NO_NUMBA", "") not in ("", "0"):
        return None
    try:
        import numba   # local: skipped with CELLGUARD_NO_NUMBA=1; may be absent (numpy kernels then)
    except ImportError:  # pragma: no cover - depends on the environment
        return None
    return numba


numba = _load_numba()
HAVE_NUMBA = numba is not None
