"""``python -m exolift``: the command line."""

from exolift.experiments.cli import main

raise SystemExit(main())
