"""The paper's networks as plain ``nn.Module`` builders; every hyperparameter a keyword.

Outputs are class logits. The paper ends each net in a sigmoid layer trained with
categorical cross-entropy; we use logits with softmax cross-entropy, the form that loss
assumes, so the class probabilities sum to one and soft voting adds comparable numbers.
"""

from fillsense.nets.channels_last import use_channels_last
from fillsense.nets.cnn import build_cnn, conv_blocks_for
from fillsense.nets.fusion import SensorFusionNet, build_sensor_fusion
from fillsense.nets.mlp import build_mlp
from fillsense.nets.temporal import (
    TemporalFusionNet,
    TemporalNet,
    build_temporal_fusion,
    build_temporal_stacking,
)

__all__ = [
    "SensorFusionNet",
    "TemporalFusionNet",
    "TemporalNet",
    "build_cnn",
    "build_mlp",
    "build_sensor_fusion",
    "build_temporal_fusion",
    "build_temporal_stacking",
    "conv_blocks_for",
    "use_channels_last",
]
