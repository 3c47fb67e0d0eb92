"""endomd-batch: offline batch EndoMD-SLAM over cohorts of colonoscopy RGB-D recordings."""

__version__ = "0.1.0"
