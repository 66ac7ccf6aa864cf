"""Dataclass configurations of the policy modules (LeRobot-style: configuration apart from modeling).

Every config round-trips through plain JSON (``to_dict`` / ``from_dict``) so that a checkpoint's
``config.json`` fully describes the architecture; ``from_dict`` rejects unknown and missing
fields by name instead of silently ignoring them.
"""

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from hvla.keys import ACTION_DIM, CHUNK_SIZE, STATE_DIM

#: Width of Qwen2.5-0.5B, the paper's backbone LLM (and hence of its action head).
PAPER_WIDTH = 896
#: Qwen2.5-0.5B has 24 layers; head block i reads layer i + 1.
PAPER_NUM_BLOCKS = 24
#: Learnable action queries appended to the backbone input (VLA-Adapter's NUM_TOKENS).
NUM_ACTION_QUERIES = 64
#: Vision encoders of ``Qwen2BackboneConfig``: a from-scratch patch encoder, or upstream's fused DINOv2 + SigLIP ViTs.
VISION_ENCODERS = ("patch", "dinosiglip")
#: timm architectures of upstream VLA-Adapter's fused encoder (prismatic's "dinosiglip-vit-so-224px"), DINOv2 first.
DINOSIGLIP_TIMM_MODELS = ("vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224")
#: Upstream VLA-Adapter's inference prompt for its Qwen2.5 checkpoints (``use_minivlm``), instruction lower-cased.
VLA_ADAPTER_PROMPT = (
    "<|im_start|>system\nYou are Qwen, created by Alibaba Cloud. You are a helpful assistant.<|im_end|>\n"
    "<|im_start|>user\nWhat action should the robot take to {instruction}?<|im_end|>\n<|im_start|>assistant\n"
)


def _check_type(value: Any, expected: Any, where: str) -> None:
    """Reject JSON values of the wrong scalar type (``bool`` is not an ``int`` here)."""
    if expected not in (int, float, bool, str):
        return
    allowed = (int, float) if expected is float else (expected,)
    if (isinstance(value, bool) and expected is not bool) or not isinstance(value, allowed):
        raise ValueError(f"{where}: expected {expected.__name__}, got {value!r}")


def _from_dict(cls: type, data: dict[str, Any], where: str, **built: Any) -> Any:
    """Build dataclass ``cls`` from JSON ``data`` plus already-built nested ``built`` values.

    Unknown, missing and wrongly typed fields raise ValueError naming them.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; {cls.__name__} has {sorted(fields)}")
    given = set(data) | set(built)
    missing = [
        name
        for name, f in fields.items()
        if name not in given and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ValueError(f"{where}: missing required field(s) {missing}")
    for name, value in data.items():
        _check_type(value, fields[name].type, f"{where}.{name}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    try:
        return cls(**values, **built)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: {err}") from err


def _check_divisible(width: int, num_heads: int, owner: str) -> None:
    if width % num_heads:
        raise ValueError(f"{owner}: width {width} is not divisible by num_heads {num_heads}")


@dataclass
class ActionHeadConfig:
    """The bridge-attention ("Pro") action head. Defaults are a small CPU model; see ``paper()``."""

    width: int = 128
    num_blocks: int = 4
    num_heads: int = 8
    chunk_size: int = CHUNK_SIZE
    action_dim: int = ACTION_DIM
    rope_base: float = 10000.0
    #: Std of the Gaussian noise added to the (otherwise zero) stem input in training mode.
    stem_noise_std: float = 0.02

    def __post_init__(self) -> None:
        _check_divisible(self.width, self.num_heads, "ActionHeadConfig")
        if (self.width // self.num_heads) % 2:
            raise ValueError(f"ActionHeadConfig: head dim {self.width // self.num_heads} must be even for RoPE")
        if min(self.num_blocks, self.chunk_size, self.action_dim) < 1:
            raise ValueError("ActionHeadConfig: num_blocks, chunk_size and action_dim must be >= 1")

    @classmethod
    def paper(cls) -> "ActionHeadConfig":
        """VLA-Adapter Pro's head: width 896, 24 blocks, 8 heads (179,286,047 parameters)."""
        return cls(width=PAPER_WIDTH, num_blocks=PAPER_NUM_BLOCKS)


@dataclass
class CompactBackboneConfig:
    """Small vision-language transformer trainable from scratch on CPU (no downloads)."""

    type: ClassVar[str] = "compact"
    width: int = 128
    num_layers: int = 4
    num_heads: int = 4
    mlp_ratio: int = 2
    image_size: int = 128
    patch_size: int = 16
    #: Hash buckets of the word-hashing instruction tokenizer (id 0 is padding).
    vocab_size: int = 4096
    max_instruction_tokens: int = 16
    num_action_queries: int = NUM_ACTION_QUERIES

    def __post_init__(self) -> None:
        _check_divisible(self.width, self.num_heads, "CompactBackboneConfig")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"CompactBackboneConfig: image_size {self.image_size} is not a multiple of patch_size {self.patch_size}"
            )


@dataclass
class Qwen2BackboneConfig:
    """VLA-Adapter-style backbone: a Qwen2 LLM loaded from a local directory (never downloaded).

    ``llm_path`` must hold a ``transformers`` Qwen2 checkpoint and its tokenizer. The vision side
    is a vision encoder of width ``vision_width`` followed by VLA-Adapter's fused-projector MLP
    to the LLM width; 224 / 14 gives 256 patches per camera, 512 task tokens, as upstream.
    ``vla_adapter()`` gives upstream's own encoder and prompt.
    """

    type: ClassVar[str] = "qwen2"
    llm_path: str
    image_size: int = 224
    patch_size: int = 14
    #: Width of the vision encoder's patch features (the fused DINOv2 + SigLIP encoder: their widths summed, 2176).
    vision_width: int = 256
    #: "patch": a from-scratch ``PatchEncoder``; "dinosiglip": upstream's fused DINOv2 + SigLIP timm ViTs
    #: (``hvla.modules.vision``; their weights come from a converted checkpoint, see ``hvla.modules.upstream``).
    vision_encoder: str = "patch"
    #: The fused encoder's two timm architectures, DINOv2 first (built without weights).
    timm_models: tuple[str, ...] = DINOSIGLIP_TIMM_MODELS
    #: timm keyword arguments applied to both ViTs, e.g. {"embed_dim": 32, "depth": 3, "num_heads": 2} for a
    #: small model of the same layout; empty for the published architectures.
    vit_overrides: dict[str, int] = field(default_factory=dict)
    #: Prompt tokens the LLM reads; longer prompts are cut, with a warning once per prompt.
    max_instruction_tokens: int = 64
    num_action_queries: int = NUM_ACTION_QUERIES
    prompt_template: str = "In: What action should the robot take to {instruction}?\nOut:"
    #: Lower-case the instruction before it fills the prompt (upstream does).
    lowercase_instruction: bool = False
    #: Prompt tokens that come before the vision tokens (upstream: 1, the vision follows the prompt's first token).
    prompt_tokens_before_vision: int = 0

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(
                f"Qwen2BackboneConfig: image_size {self.image_size} is not a multiple of patch_size {self.patch_size}"
            )
        if "{instruction}" not in self.prompt_template:
            raise ValueError("Qwen2BackboneConfig: prompt_template must contain '{instruction}'")
        if self.vision_encoder not in VISION_ENCODERS:
            raise ValueError(f"Qwen2BackboneConfig: vision_encoder must be one of {VISION_ENCODERS}, got {self.vision_encoder!r}")
        if self.vision_encoder == "dinosiglip" and len(self.timm_models) != 2:
            raise ValueError(f"Qwen2BackboneConfig: timm_models must name 2 ViTs (DINOv2, SigLIP), got {self.timm_models}")
        if not isinstance(self.vit_overrides, dict) or not all(isinstance(k, str) for k in self.vit_overrides):
            raise ValueError(
                f"Qwen2BackboneConfig: vit_overrides must map timm argument names to values, got {self.vit_overrides!r}"
            )
        if self.prompt_tokens_before_vision < 0:
            raise ValueError(
                f"Qwen2BackboneConfig: prompt_tokens_before_vision must be >= 0, got {self.prompt_tokens_before_vision}"
            )

    @classmethod
    def vla_adapter(cls, llm_path: str, **fields: Any) -> "Qwen2BackboneConfig":
        """Upstream VLA-Adapter's backbone: the fused DINOv2 + SigLIP encoder, its prompt (lower-cased
        instruction, vision after the prompt's first token); ``fields`` override any other field."""
        defaults: dict[str, Any] = {
            "vision_encoder": "dinosiglip",
            "vision_width": 2176,
            "prompt_template": VLA_ADAPTER_PROMPT,
            "lowercase_instruction": True,
            "prompt_tokens_before_vision": 1,
            "max_instruction_tokens": 256,
        }
        return cls(llm_path=llm_path, **{**defaults, **fields})


BackboneConfig = CompactBackboneConfig | Qwen2BackboneConfig
BACKBONE_CONFIGS: dict[str, type] = {c.type: c for c in (CompactBackboneConfig, Qwen2BackboneConfig)}


@dataclass
class HealthVLAConfig:
    """Full policy: backbone + proprio/health projectors + action head + normalisation.

    ``use_health=False`` gives the health-blind baseline: the same model without the Health
    Projector (its state dict is the conditioned one's minus ``health_projector`` entries).
    """

    backbone: BackboneConfig = field(default_factory=CompactBackboneConfig)
    head: ActionHeadConfig = field(default_factory=ActionHeadConfig)
    use_health: bool = True
    #: Hidden width of the Health Projector MLP (896 in the paper).
    health_hidden_dim: int = 128
    #: Project f_h(h) - f_h(1), so a healthy arm gets the base's input exactly (not in the paper).
    healthy_anchored: bool = False
    #: Add ``HealthResidual`` after the head (hidden width ``health_hidden_dim``; not in the paper).
    health_residual: bool = False
    state_dim: int = STATE_DIM
    #: Action dims passed through normalisation unchanged: the gripper (-1 open, +1 close).
    unnormalized_action_dims: tuple[int, ...] = (ACTION_DIM - 1,)
    #: The head's gripper values (the last action dim, unnormalised) for (open, close). The env's are
    #: (-1, 1); upstream VLA-Adapter's (1, 0). Actions are mapped to the env's convention and targets back.
    gripper_open_close: tuple[float, float] = (-1.0, 1.0)
    #: Send the env sign(gripper), i.e. -1 or +1, as upstream does when it executes an action.
    binarize_gripper: bool = False
    #: Image augmentation (``hvla.modules.augmentation``): crop area (0.9 in the paper, 1 = none)
    #: and colour jitter, applied in training mode; eval mode takes the centre crop.
    image_crop_area: float = 1.0
    color_jitter: bool = False

    def __post_init__(self) -> None:
        if self.health_residual and not self.use_health:
            raise ValueError("HealthVLAConfig: health_residual needs use_health=True (it reads the health vector)")
        bad = [d for d in self.unnormalized_action_dims if not 0 <= d < self.head.action_dim]
        if bad:
            raise ValueError(f"HealthVLAConfig: unnormalized_action_dims {bad} outside 0..{self.head.action_dim - 1}")
        if len(self.gripper_open_close) != 2 or self.gripper_open_close[0] == self.gripper_open_close[1]:
            raise ValueError(f"HealthVLAConfig: gripper_open_close must be two different values, got {self.gripper_open_close}")
        gripper_dim = self.head.action_dim - 1
        if self.custom_gripper and gripper_dim not in self.unnormalized_action_dims:
            raise ValueError(
                f"HealthVLAConfig: gripper_open_close / binarize_gripper need the gripper dim {gripper_dim} in unnormalized_action_dims"
            )

    @property
    def custom_gripper(self) -> bool:
        """Whether the head's gripper convention differs from the env's (-1 open, +1 close, not rounded)."""
        return tuple(self.gripper_open_close) != (-1.0, 1.0) or self.binarize_gripper

    @classmethod
    def paper(cls, llm_path: str) -> "HealthVLAConfig":
        """The paper's model: Qwen2.5-0.5B backbone at ``llm_path``, Pro head, 810,880-parameter projector."""
        return cls(
            backbone=Qwen2BackboneConfig(llm_path=llm_path),
            head=ActionHeadConfig.paper(),
            health_hidden_dim=PAPER_WIDTH,
            image_crop_area=0.9,
            color_jitter=True,
        )

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["backbone"] = {"type": self.backbone.type, **data["backbone"]}
        if "timm_models" in data["backbone"]:
            data["backbone"]["timm_models"] = list(self.backbone.timm_models)
        data["unnormalized_action_dims"] = list(self.unnormalized_action_dims)
        data["gripper_open_close"] = list(self.gripper_open_close)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "HealthVLAConfig":
        if not isinstance(data, dict):
            raise ValueError(f"config: expected a JSON object, got {type(data).__name__}")
        data = dict(data)
        built = {}
        if "backbone" in data:
            backbone = data.pop("backbone")
            kind = backbone.get("type") if isinstance(backbone, dict) else None
            if kind not in BACKBONE_CONFIGS:
                raise ValueError(
                    f"config.backbone: 'type' must be one of {sorted(BACKBONE_CONFIGS)}, got {kind!r}"
                )
            fields = {k: v for k, v in backbone.items() if k != "type"}
            built["backbone"] = _from_dict(BACKBONE_CONFIGS[kind], fields, "config.backbone")
        if "head" in data:
            built["head"] = _from_dict(ActionHeadConfig, data.pop("head"), "config.head")
        return _from_dict(cls, data, "config", **built)


@dataclass
class HealthEstimatorConfig:
    """The health estimator (``hvla.modules.HealthEstimator``): an MLP over the last ``window`` proprioception
    frames and their step-to-step differences, each channel normalised by its training q01/q99."""

    #: Saved in ``config.json`` to tell an estimator checkpoint from a policy's.
    TYPE: ClassVar[str] = "health_estimator"
    #: Steps of motion the estimate reads (20 Hz: 16 steps are 0.8 s).
    window: int = 16
    hidden_dims: tuple[int, ...] = (256, 256)
    #: The joints it estimates; the others it reports healthy (1), e.g. joints whose weakness the motion does not show.
    joints: tuple[int, ...] = tuple(range(7))

    def __post_init__(self) -> None:
        self.hidden_dims = tuple(self.hidden_dims)
        self.joints = tuple(self.joints)
        if not self.joints or len(set(self.joints)) != len(self.joints) or not all(0 <= j < 7 for j in self.joints):
            raise ValueError(f"HealthEstimatorConfig: joints must be distinct joint ids in 0..6, got {self.joints}")
        if self.window < 2:
            raise ValueError(f"HealthEstimatorConfig: window must be >= 2 steps (motion needs two), got {self.window}")
        if not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ValueError(f"HealthEstimatorConfig: hidden_dims must be positive widths, got {self.hidden_dims}")

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.TYPE, "window": self.window, "hidden_dims": list(self.hidden_dims), "joints": list(self.joints)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "HealthEstimatorConfig":
        if not isinstance(data, dict) or data.get("type") != cls.TYPE:
            found = data.get("type", "a policy's") if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"config: not a health estimator's (type {cls.TYPE!r}), got {found}")
        return _from_dict(cls, {k: v for k, v in data.items() if k != "type"}, "config")
