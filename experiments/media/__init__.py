"""Looking at a trial: headless videos (:mod:`.video`) and rerun recordings (:mod:`.rerun_log`)."""
