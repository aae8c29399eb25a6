"""``python -m casadical`` — the same as the ``casadical`` command."""

import sys

from .cli import main

sys.exit(main())
