"""sparmodel: the SparScene model (PyTorch), its training, the official WOMD motion metrics,
predictions, submissions and the CPU demo, on graphs from :mod:`scenegraph`.

Public API (``from sparmodel import ...``; everything else is internal)::

    model      ModelConfig, SparSceneModel, ModelOutput, count_parameters, load_pretrained,
               export_onnx, onnx_session, run_onnx, load_model, Blocking, BLOCKING_CHOICES, BLOCKING_PRESETS
    data       GraphBatch, SceneDataset, SceneBatchSampler, make_loader, collate_scenes,
               load_graphs
    training   TrainConfig, train, TrainResult, TrainHistory, StepRecord, Schedule, train_step,
               make_optimizer, trajectory_loss
    metrics    compute_motion_metrics, MetricsConfig, MotionMetrics, GroundTruth, TrajectoryType,
               object_metrics, joint_metrics, group_metrics, aggregate, ObjectMetrics, EVAL_TYPES,
               top_modes
    outputs    Predictions, JointPredictions, STEPS_10HZ, predictions_from_graph,
               read_predictions, write_predictions, joint_from_marginal, predict_graphs, predict_all,
               SubmissionHeader, read_submission, write_submission
    evaluation evaluate_predictions, evaluate_joint_predictions, evaluate_constant_velocity,
               evaluate_model, constant_velocity_scenario, constant_velocity_predictions
    demo       DemoConfig, run_demo

The latency benchmark's parts are the public API of :mod:`sparmodel.bench`. Names are imported
on first use (PEP 562): ``import sparmodel`` loads neither torch nor numpy. ``sparmodel.train``
is the function even once the submodule of that name is loaded.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from womd_io.lazy import export_lazily

if TYPE_CHECKING:
    from sparmodel.baselines_cv import constant_velocity_predictions, constant_velocity_scenario
    from sparmodel.batch import GraphBatch
    from sparmodel.blocking import BLOCKING_CHOICES, BLOCKING_PRESETS, Blocking
    from sparmodel.checkpoint import load_model
    from sparmodel.config import ModelConfig, TrainConfig
    from sparmodel.data import (
        SceneBatchSampler,
        SceneDataset,
        collate_scenes,
        load_graphs,
        make_loader,
    )
    from sparmodel.demo import run_demo
    from sparmodel.demo_config import DemoConfig
    from sparmodel.evaluate import (
        evaluate_constant_velocity,
        evaluate_joint_predictions,
        evaluate_model,
        evaluate_predictions,
    )
    from sparmodel.export import export_onnx, load_pretrained, onnx_session, run_onnx
    from sparmodel.interactive import JointPredictions, joint_from_marginal
    from sparmodel.loss import trajectory_loss
    from sparmodel.metrics import (
        EVAL_TYPES,
        GroundTruth,
        MetricsConfig,
        MotionMetrics,
        ObjectMetrics,
        TrajectoryType,
        aggregate,
        compute_motion_metrics,
        group_metrics,
        joint_metrics,
        object_metrics,
        top_modes,
    )
    from sparmodel.model import ModelOutput, SparSceneModel, count_parameters
    from sparmodel.predict import predict_all, predict_graphs
    from sparmodel.predictions import (
        STEPS_10HZ,
        Predictions,
        predictions_from_graph,
        read_predictions,
        write_predictions,
    )
    from sparmodel.submission import SubmissionHeader, read_submission, write_submission
    from sparmodel.train import (
        Schedule,
        StepRecord,
        TrainHistory,
        TrainResult,
        make_optimizer,
        train,
        train_step,
    )

#: public name -> defining module
_EXPORTS = {
    **dict.fromkeys(
        ("constant_velocity_predictions", "constant_velocity_scenario"), "sparmodel.baselines_cv"
    ),
    "GraphBatch": "sparmodel.batch",
    **dict.fromkeys(("BLOCKING_CHOICES", "BLOCKING_PRESETS", "Blocking"), "sparmodel.blocking"),
    "load_model": "sparmodel.checkpoint",
    **dict.fromkeys(("ModelConfig", "TrainConfig"), "sparmodel.config"),
    **dict.fromkeys(
        ("SceneBatchSampler", "SceneDataset", "collate_scenes", "load_graphs", "make_loader"),
        "sparmodel.data",
    ),
    "run_demo": "sparmodel.demo",
    "DemoConfig": "sparmodel.demo_config",
    **dict.fromkeys(
        ("evaluate_constant_velocity", "evaluate_joint_predictions", "evaluate_model",
         "evaluate_predictions"),
        "sparmodel.evaluate",
    ),
    **dict.fromkeys(
        ("export_onnx", "load_pretrained", "onnx_session", "run_onnx"), "sparmodel.export"
    ),
    **dict.fromkeys(("JointPredictions", "joint_from_marginal"), "sparmodel.interactive"),
    "trajectory_loss": "sparmodel.loss",
    **dict.fromkeys(
        ("EVAL_TYPES", "GroundTruth", "MetricsConfig", "MotionMetrics", "ObjectMetrics",
         "TrajectoryType", "aggregate", "compute_motion_metrics", "group_metrics",
         "joint_metrics", "object_metrics", "top_modes"),
        "sparmodel.metrics",
    ),
    **dict.fromkeys(("ModelOutput", "SparSceneModel", "count_parameters"), "sparmodel.model"),
    **dict.fromkeys(("predict_all", "predict_graphs"), "sparmodel.predict"),
    **dict.fromkeys(
        ("STEPS_10HZ", "Predictions", "predictions_from_graph", "read_predictions",
         "write_predictions"),
        "sparmodel.predictions",
    ),
    **dict.fromkeys(
        ("SubmissionHeader", "read_submission", "write_submission"), "sparmodel.submission"
    ),
    **dict.fromkeys(
        ("Schedule", "StepRecord", "TrainHistory", "TrainResult", "make_optimizer", "train",
         "train_step"),
        "sparmodel.train",
    ),
}  # fmt: skip

export_lazily(__name__, _EXPORTS)

__all__ = [
    "BLOCKING_CHOICES",
    "BLOCKING_PRESETS",
    "EVAL_TYPES",
    "STEPS_10HZ",
    "Blocking",
    "DemoConfig",
    "GraphBatch",
    "GroundTruth",
    "JointPredictions",
    "MetricsConfig",
    "ModelConfig",
    "ModelOutput",
    "MotionMetrics",
    "ObjectMetrics",
    "Predictions",
    "SceneBatchSampler",
    "SceneDataset",
    "SparSceneModel",
    "SubmissionHeader",
    "TrainConfig",
    "Schedule",
    "StepRecord",
    "TrainHistory",
    "TrainResult",
    "TrajectoryType",
    "aggregate",
    "collate_scenes",
    "compute_motion_metrics",
    "constant_velocity_predictions",
    "constant_velocity_scenario",
    "count_parameters",
    "evaluate_constant_velocity",
    "evaluate_joint_predictions",
    "evaluate_model",
    "evaluate_predictions",
    "export_onnx",
    "group_metrics",
    "joint_from_marginal",
    "joint_metrics",
    "load_graphs",
    "load_model",
    "load_pretrained",
    "make_loader",
    "make_optimizer",
    "object_metrics",
    "onnx_session",
    "predict_all",
    "predict_graphs",
    "predictions_from_graph",
    "read_predictions",
    "read_submission",
    "run_onnx",
    "run_demo",
    "train",
    "top_modes",
    "train_step",
    "trajectory_loss",
    "write_predictions",
    "write_submission",
]
