"""The configuration of ``recipes/convert_vla_adapter.py``."""

from dataclasses import dataclass, field
from pathlib import Path

from hvla.configs import require
from hvla.modules.upstream import UPSTREAM_CHUNK_SIZE


@dataclass
class ConvertVLAAdapterConfig:
    """Convert an upstream VLA-Adapter checkpoint into a HealthConditionedVLA checkpoint (nothing is downloaded)."""

    # The upstream checkpoint directory: config.json, model.safetensors, action_head--*checkpoint.pt,
    # proprio_projector--*checkpoint.pt, dataset_statistics.json and the tokenizer.
    source: Path
    # Where the hvla checkpoint goes (its Qwen2 LLM and tokenizer in <output>/language_model).
    output: Path
    # The dataset_statistics.json entry that normalises state and actions (null: its only one).
    unnorm_key: str | None = None
    # Add the paper's Health Projector, zero-initialised: the model then predicts exactly what upstream's does.
    use_health: bool = True
    # Actions per chunk (upstream's NUM_ACTIONS_CHUNK; its checkpoints do not record it).
    chunk_size: int = UPSTREAM_CHUNK_SIZE
    # timm keyword arguments applied to both ViTs, for checkpoints of smaller ViTs of the same layout
    # (e.g. '{embed_dim: 32, depth: 3, num_heads: 2}'); empty for upstream's published ViTs.
    vit_overrides: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        require(self.source.is_dir(), f"--source {self.source}: no upstream checkpoint directory there")
        require(self.output.resolve() != self.source.resolve(), "--output must not be the --source directory")
        require(self.chunk_size >= 1, f"--chunk_size must be >= 1, got {self.chunk_size}")
