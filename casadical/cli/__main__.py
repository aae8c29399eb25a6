"""``python -m casadical`` — the same as the ``casadical`` command."""

import sys

from . import main

sys.exit(main())
