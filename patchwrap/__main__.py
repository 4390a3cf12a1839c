"""``python -m patchwrap`` is the ``patchwrap`` command."""

from .cli import main

raise SystemExit(main())
