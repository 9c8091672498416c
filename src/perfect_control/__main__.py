"""``python -m perfect_control``: the console script."""

from .cli.main import main

raise SystemExit(main())
