"""One closed-loop trial, from settings to a trial folder.

- :mod:`.spec`: what a trial runs (:class:`TrialSpec`) and its checks;
- :mod:`.options`: everything else about it (:class:`TrialOptions`, the ``--config`` loader);
- :mod:`.engine`: the simulation loop (:class:`Trial`): scenario, the human's drive, the
  followers, the recorder, the divergence guards;
- :mod:`.drives`: what drives the exoskeleton (none, prescribed, the controller cascade);
- :mod:`.calibration`: the payload-gain calibration lifts;
- :mod:`.run`: :func:`run_trial`: calibration, the loop, static optimisation, EMG, metrics;
- :mod:`.outputs`: :func:`write_trial`: ``summary.json`` and ``timeseries.parquet``.
"""

from exolift.experiments.trial.drives import (
    ControllerDrive,
    ExoDrive,
    NoDrive,
    PrescribedHipTorque,
    make_drive,
)
from exolift.experiments.trial.engine import Trial, TrialResult
from exolift.experiments.trial.options import TrialOptions, load_config
from exolift.experiments.trial.outputs import write_trial
from exolift.experiments.trial.run import run_trial
from exolift.experiments.trial.spec import TrackingGains, TrialError, TrialSpec

__all__ = [
    "ControllerDrive",
    "ExoDrive",
    "NoDrive",
    "PrescribedHipTorque",
    "TrackingGains",
    "Trial",
    "TrialError",
    "TrialOptions",
    "TrialResult",
    "TrialSpec",
    "load_config",
    "make_drive",
    "run_trial",
    "write_trial",
]
