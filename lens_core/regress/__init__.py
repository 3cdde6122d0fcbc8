"""CoordiNet camera pose regression (Moreau et al., WACV 2022), trained on real + synthetic views (LENS sec. 3.5).

    config = regress_preset("cpu")                       # ImageNet MobileNetV2; or "paper" (EfficientNet-b3)
    result = train_regressor(real_scene, [synthetic_scene], config, "out/regress")
    regressor = load_regressor("out/regress")            # PoseRegressor
    estimate = regressor.localize(images)                # PoseEstimate: (N, 4, 4) poses, (N, 6, 6) covariances
    errors = evaluate(regressor, scene, "test")          # PoseErrors in metres
"""

from lens_core.regress.augment import augment_batch, colour_jitter, random_resized_crop
from lens_core.regress.checkpoint import RegressCheckpoint, load_regressor, read_checkpoint, save_checkpoint
from lens_core.regress.config import (
    BACKBONES,
    PRESETS,
    AugmentConfig,
    CoordiNetConfig,
    RegressConfig,
    TrainConfig,
    parse_image_size,
    regress_preset,
)
from lens_core.regress.data import (
    MixedBatchSampler,
    PoseDataset,
    PoseSample,
    fit_pose_normalization,
    mixed_dataset,
    pose_targets,
)
from lens_core.regress.errors import RegressError
from lens_core.regress.evaluate import (
    PoseEstimate,
    PoseRegressor,
    estimate_from_prediction,
    evaluate,
    localize_scene,
    plot_error_cdf,
)
from lens_core.regress.loss import PoseLoss, heteroscedastic_loss, quaternion_angle
from lens_core.regress.model import CoordiNet, PosePrediction, build_backbone, load_backbone_weights
from lens_core.regress.train import EpochRecord, TrainedRegressor, train_regressor
from lens_core.regress.weights import (
    PRETRAINED_WEIGHTS,
    PretrainedWeights,
    ensure_pretrained_weights,
    fetch_pretrained_weights,
)

__all__ = [
    "BACKBONES",
    "PRESETS",
    "PRETRAINED_WEIGHTS",
    "AugmentConfig",
    "CoordiNet",
    "CoordiNetConfig",
    "EpochRecord",
    "MixedBatchSampler",
    "PoseDataset",
    "PoseEstimate",
    "PoseLoss",
    "PosePrediction",
    "PretrainedWeights",
    "PoseRegressor",
    "PoseSample",
    "RegressCheckpoint",
    "RegressConfig",
    "RegressError",
    "TrainConfig",
    "TrainedRegressor",
    "augment_batch",
    "build_backbone",
    "colour_jitter",
    "ensure_pretrained_weights",
    "estimate_from_prediction",
    "evaluate",
    "fetch_pretrained_weights",
    "fit_pose_normalization",
    "heteroscedastic_loss",
    "load_backbone_weights",
    "load_regressor",
    "localize_scene",
    "mixed_dataset",
    "parse_image_size",
    "plot_error_cdf",
    "pose_targets",
    "quaternion_angle",
    "random_resized_crop",
    "read_checkpoint",
    "regress_preset",
    "save_checkpoint",
    "train_regressor",
]
