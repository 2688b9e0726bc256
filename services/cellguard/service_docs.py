"""``python -m cellguard.service_docs``: the service READMEs' renderer, now ``cellguard.tools.service_docs``.

A shim kept on purpose: the README documented this module path (``--write`` after changing a
service's settings, ``--check``), so the command stays.
"""

import sys

from cellguard.tools.service_docs import main

if __name__ == "__main__":
    sys.exit(main())
