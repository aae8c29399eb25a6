"""``python -m casadical`` — the same as the ``casadical`` command."""

from . import console_main

console_main()
