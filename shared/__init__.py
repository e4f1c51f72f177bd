"""Code both DELTA processes import: the wire protocol, weight digests, descriptor models and
their pretrained weights, the method's configuration and process-wide torch settings. Nothing in
here imports ``tracker_proc``, ``learner_proc`` or ``tools``."""
