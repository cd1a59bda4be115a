"""exolift: a MuJoCo testbed for active back-support exoskeletons.

One import name. The sub-packages are installed from the repository's top-level folders:

- ``exolift.sim``: subjects, the human, the exoskeleton, boxes, scenes, motions;
- ``exolift.controllers``: the paper's controller cascade (IMU, law, payload gain, SEA loop);
- ``exolift.perception``: hip camera and ToF models, detector, selection, payload classifier;
- ``exolift.experiments``: trials, biomechanics, campaigns, analysis, media, envs, the CLI;
- ``exolift.assets``: MJCF templates, tables, the box catalogue and the trained weights;
- ``exolift.benchmarks``: the performance benchmarks behind ``exolift bench``.
"""

from __future__ import annotations

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("exolift")
except _metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
