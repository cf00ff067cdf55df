"""``python -m torusfit``: the ``torusfit`` command (see ``python -m torusfit --help``)."""

from .cli import main

raise SystemExit(main())
