"""The mapping stage: the typed configuration, calibration of the beam model, the offline pipeline and the online mapper that follows a gtsam backend."""
