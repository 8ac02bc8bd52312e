"""``python -m sma_hil``: the same as the ``sma-hil`` console script."""

from .cli import main

raise SystemExit(main())
