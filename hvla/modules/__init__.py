"""Policy modules: backbones, the bridge-attention action head, the Health Projector and the
``HealthConditionedVLA`` policy that composes them as TensorDictModules."""

from hvla.modules.action_head import BridgeAttentionActionHead, BridgeAttentionBlock, RotaryEmbedding
from hvla.modules.backbones import CompactVLBackbone, HashingTokenizer, PatchEncoder, Qwen2VLABackbone
from hvla.modules.chunking import ChunkedPolicy
from hvla.modules.configs import (
    ActionHeadConfig,
    CompactBackboneConfig,
    HealthEstimatorConfig,
    HealthVLAConfig,
    Qwen2BackboneConfig,
)
from hvla.modules.health_estimator import HealthEstimator, HealthLatch
from hvla.modules.normalization import ACTION_STATS_KEY, STATE_STATS_KEY, BoundsQ99Normalizer, GripperConvention
from hvla.modules.policy import (
    ACTION_QUERY_FEATURES_KEY,
    NORMALIZED_CHUNK_KEY,
    NORMALIZED_STATE_KEY,
    PAPER_TRAINABLE_GROUPS,
    PROPRIO_TOKEN_KEY,
    TASK_FEATURES_KEY,
    HealthConditionedVLA,
    read_checkpoint,
    weights_digest,
    write_pretrained,
)
from hvla.modules.projectors import HealthProjector, HealthResidual, ProprioProjector, VisionProjector, validate_health_batch
from hvla.modules.upstream import convert_vla_adapter
from hvla.modules.vision import FusedViTEncoder

__all__ = [
    "ACTION_QUERY_FEATURES_KEY",
    "ACTION_STATS_KEY",
    "ActionHeadConfig",
    "BoundsQ99Normalizer",
    "BridgeAttentionActionHead",
    "BridgeAttentionBlock",
    "ChunkedPolicy",
    "CompactBackboneConfig",
    "CompactVLBackbone",
    "FusedViTEncoder",
    "GripperConvention",
    "HashingTokenizer",
    "HealthConditionedVLA",
    "HealthEstimator",
    "HealthEstimatorConfig",
    "HealthLatch",
    "HealthProjector",
    "HealthResidual",
    "HealthVLAConfig",
    "NORMALIZED_CHUNK_KEY",
    "NORMALIZED_STATE_KEY",
    "PAPER_TRAINABLE_GROUPS",
    "PROPRIO_TOKEN_KEY",
    "PatchEncoder",
    "ProprioProjector",
    "Qwen2BackboneConfig",
    "Qwen2VLABackbone",
    "RotaryEmbedding",
    "STATE_STATS_KEY",
    "TASK_FEATURES_KEY",
    "VisionProjector",
    "convert_vla_adapter",
    "read_checkpoint",
    "validate_health_batch",
    "weights_digest",
    "write_pretrained",
]
