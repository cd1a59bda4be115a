"""``python -m exolift.experiments``: the command line (same as ``python -m exolift``)."""

from exolift.experiments.cli import main

raise SystemExit(main())
