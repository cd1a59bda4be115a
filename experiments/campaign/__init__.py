"""``exolift campaign``: many trials of a virtual cohort, in parallel, resumable.

- :mod:`.design`: the design and the trial list it plans (ids and seeds);
- :mod:`.state`: the campaign folder (``campaign.json``, finished trials, resuming);
- :mod:`.runner`: running the trials on a backend (:func:`run_campaign`);
- :mod:`.tables`: ``results.parquet`` / ``decisions.parquet`` and the analysis on top;
- :mod:`.backends`: where trials run (in process, spawned workers, Ray);
- :mod:`.cohort`: the virtual subjects.
"""

from exolift.experiments.campaign.design import (
    CampaignDesign,
    CampaignError,
    TrialTask,
    conditions,
    plan,
    trial_id,
    trial_seed,
)
from exolift.experiments.campaign.runner import (
    CampaignOutcome,
    default_trial_fn,
    execute_trial,
    run_campaign,
    task_spec,
)
from exolift.experiments.campaign.state import load_campaign, open_campaign
from exolift.experiments.campaign.tables import (
    CUFF_LEVER_PER_HEIGHT,
    build_and_analyse,
    build_results,
    decision_rows,
    trial_rows,
)

__all__ = [
    "CUFF_LEVER_PER_HEIGHT",
    "CampaignDesign",
    "CampaignError",
    "CampaignOutcome",
    "TrialTask",
    "build_and_analyse",
    "build_results",
    "conditions",
    "decision_rows",
    "default_trial_fn",
    "execute_trial",
    "load_campaign",
    "open_campaign",
    "plan",
    "run_campaign",
    "task_spec",
    "trial_id",
    "trial_rows",
    "trial_seed",
]
