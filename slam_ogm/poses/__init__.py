"""Sensor poses from the scans themselves: KISS-ICP laser odometry and a gtsam pose graph,
in one batch (`estimate_poses`) or scan by scan (`OnlineFrontEnd`, `online_key_scans`)."""

from .config import OdometryConfig, PoseEstimationConfig, PoseGraphConfig
from .estimate import PoseEstimate, PoseEvaluation, estimate_poses, evaluate_on_log, poses_from_values
from .metrics import align_se2, ate_rmse, rpe
from .odometry import run_odometry
from .online_frontend import KeyScan, OnlineFrontEnd, online_key_scans
from .posegraph import array_to_values, values_to_array

__all__ = ["PoseEstimate", "PoseEstimationConfig", "PoseEvaluation", "estimate_poses", "evaluate_on_log",
           "poses_from_values", "align_se2", "ate_rmse", "rpe", "OdometryConfig", "run_odometry",
           "PoseGraphConfig", "array_to_values", "values_to_array", "KeyScan", "OnlineFrontEnd",
           "online_key_scans"]
