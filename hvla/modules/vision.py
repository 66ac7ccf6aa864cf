"""Upstream VLA-Adapter's vision encoder: prismatic's fused DINOv2 + SigLIP featurizer, from timm.

Both ViTs are built from their timm architectures without weights (``pretrained=False``: nothing
is downloaded); a converted upstream checkpoint (``hvla.modules.upstream``) fills them. Their
module names (``featurizer`` = DINOv2, ``fused_featurizer`` = SigLIP) and parameter names are
upstream's, except that timm calls LayerScale's parameter ``gamma`` where upstream's Hugging
Face port renamed it ``scale_factor``.
"""

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from hvla.keys import CAMERAS
from hvla.modules.backbones import unit_pixels


def _penultimate_block_vit(name: str, image_size: int, overrides: Mapping[str, int]) -> nn.Module:
    """timm ViT ``name`` without weights, cut after its second-to-last block (no final norm, no pooling head)."""
    try:
        import timm
    except ImportError as err:
        raise ImportError("the fused DINOv2 + SigLIP encoder needs timm: pip install -e '.[vla_adapter]'") from err
    vit = timm.create_model(name, pretrained=False, num_classes=0, img_size=image_size, **overrides)
    vit.prune_intermediate_layers(indices=[len(vit.blocks) - 2], prune_norm=True, prune_head=True)
    return vit


class FusedViTEncoder(nn.Module):
    """Camera images -> the DINOv2 and SigLIP patch features of each, concatenated per patch.

    As upstream, per camera: the image (uint8, or float in [0, 1]) is resized to ``image_size``
    (bicubic, antialiased, clamped to [0, 1]; a no-op at that size), normalised with each ViT's
    own mean and std (timm's pretrained config: ImageNet's for DINOv2, 0.5 for SigLIP) and read
    out after each ViT's second-to-last block, prefix (class, register) tokens dropped. Output
    [N, cameras * patches, width] in ``CAMERAS`` order, ``width`` the two ViTs' widths summed.
    """

    def __init__(self, timm_models: Sequence[str], image_size: int, overrides: Mapping[str, int]) -> None:
        super().__init__()
        dino, siglip = timm_models
        self.image_size = image_size
        self.featurizer = _penultimate_block_vit(dino, image_size, overrides)
        self.fused_featurizer = _penultimate_block_vit(siglip, image_size, overrides)
        self.width = self.featurizer.embed_dim + self.fused_featurizer.embed_dim
        patch_sizes = {vit.patch_embed.patch_size for vit in (self.featurizer, self.fused_featurizer)}
        if len(patch_sizes) != 1:
            raise ValueError(f"the fused ViTs {tuple(timm_models)} have different patch sizes {sorted(patch_sizes)}")
        self.patch_size = patch_sizes.pop()[0]
        for prefix, vit in (("featurizer", self.featurizer), ("fused_featurizer", self.fused_featurizer)):
            for statistic in ("mean", "std"):
                value = torch.tensor(vit.pretrained_cfg[statistic]).reshape(3, 1, 1)
                self.register_buffer(f"{prefix}_{statistic}", value, persistent=False)

    def _features(self, vit: nn.Module, pixels: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        return vit.forward_features((pixels - mean) / std)[:, vit.num_prefix_tokens :]

    def forward(self, images: Sequence[torch.Tensor]) -> torch.Tensor:
        weight = self.featurizer.patch_embed.proj.weight
        tokens = []
        for name, image in zip(CAMERAS, images, strict=True):
            pixels = unit_pixels(image, name, weight.device, weight.dtype)
            if pixels.shape[-2:] != (self.image_size, self.image_size):
                size = [self.image_size, self.image_size]
                pixels = F.interpolate(pixels, size=size, mode="bicubic", antialias=True).clamp(0, 1)
            dino = self._features(self.featurizer, pixels, self.featurizer_mean, self.featurizer_std)
            siglip = self._features(self.fused_featurizer, pixels, self.fused_featurizer_mean, self.fused_featurizer_std)
            tokens.append(torch.cat([dino, siglip], dim=-1))
        return torch.cat(tokens, dim=1)
