"""What the human's muscles do: moments to activations to an EMG proxy.

- :mod:`.muscles`: moment arms and force-length-velocity per frame, the per-trial solve;
- :mod:`.static_opt`: the static-optimisation solver (minimum squared activations);
- :mod:`.emg`: synthetic EMG from activations and the paper's EMG processing;
- :mod:`.segmentation`: lifting cycles from the trunk flexion.
"""
