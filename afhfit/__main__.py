"""``python -m afhfit``: the same as the ``afhfit`` console script."""

from .cli import main

raise SystemExit(main())
