"""``python -m precompute``: see :mod:`precompute.cli`."""

from precompute.cli import main

raise SystemExit(main())
