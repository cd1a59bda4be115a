"""The ``exolift`` command line: one module a subcommand group, :func:`main` the entry point.

:mod:`.model`, :mod:`.trial`, :mod:`.campaign` (demo, campaign, report), :mod:`.perception`
(dataset, train, eval), :mod:`.bench`; :mod:`.main` puts them together. Each module imports
the work it runs inside its handler, so ``exolift --help`` starts fast.
"""

import os

# Headless rendering on the CPU; must be set before mujoco is imported anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")

from exolift.experiments.cli.main import build_parser, main  # noqa: E402

__all__ = ["build_parser", "main"]
