"""Code both DELTA processes use: wire protocol, descriptor models, patches, MOTChallenge I/O,
metrics and configuration. Nothing in here imports ``tracker_proc`` or ``learner_proc``."""
