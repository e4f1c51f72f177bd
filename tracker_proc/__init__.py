"""The DELTA tracker process: crops, describes and associates detections, streams patches to the
learner and hot-swaps the weights it publishes. Never imports ``learner_proc``."""
