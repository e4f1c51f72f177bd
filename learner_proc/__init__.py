"""The DELTA learner process: keeps selective buffers per stream, self-labels triplets, trains the
descriptor online and publishes its weights. Never imports ``tracker_proc``."""
