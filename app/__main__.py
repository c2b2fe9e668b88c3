"""``python -m app [TRACE] [--host H] [--port P]``."""

from .server import _main

_main()
