"""``python -m casadical`` — the same as the ``casadical`` command."""

from .cli import console_main

console_main()
