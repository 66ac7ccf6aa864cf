"""The paper's image augmentation, as a policy stage so training and evaluation stay consistent.

Training mode: per camera and sample, a random crop of ``crop_area`` of the image (aspect 1)
resized back, and colour jitter (brightness 0.2, contrast and saturation [0.8, 1.2], hue 0.05).
Eval mode: the centre crop of the same area, resized back; no jitter. ``crop_area = 1`` and
``color_jitter = False`` make it the identity.
"""

import math

import torch
from torch import nn
from torchvision.transforms.v2 import ColorJitter
from torchvision.transforms.v2 import functional as F


class ImageAugmentation(nn.Module):
    """Crops (random in training, centre in eval) and jitters uint8 or [0, 1] float images [..., 3, H, W]."""

    def __init__(self, crop_area: float = 1.0, color_jitter: bool = False) -> None:
        super().__init__()
        if not 0.0 < crop_area <= 1.0:
            raise ValueError(f"crop_area must lie in (0, 1], got {crop_area}")
        self.crop_area = crop_area
        self.jitter = ColorJitter(brightness=0.2, contrast=(0.8, 1.2), saturation=(0.8, 1.2), hue=0.05) if color_jitter else None

    def forward(self, *images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self._augment(image) for image in images)

    def _augment(self, image: torch.Tensor) -> torch.Tensor:
        if self.crop_area == 1.0 and (self.jitter is None or not self.training):
            return image
        batch_shape, (channels, height, width) = image.shape[:-3], image.shape[-3:]
        flat = image.reshape(-1, channels, height, width)
        flat = flat.float() / 255 if flat.dtype == torch.uint8 else flat
        side_h, side_w = round(height * math.sqrt(self.crop_area)), round(width * math.sqrt(self.crop_area))
        if not self.training:
            top, left = (height - side_h) // 2, (width - side_w) // 2
            return F.resized_crop(flat, top, left, side_h, side_w, [height, width], antialias=True).reshape(image.shape)
        out = []
        for sample in flat:
            top = int(torch.randint(height - side_h + 1, ()))
            left = int(torch.randint(width - side_w + 1, ()))
            sample = F.resized_crop(sample, top, left, side_h, side_w, [height, width], antialias=True)
            out.append(self.jitter(sample) if self.jitter is not None else sample)
        return torch.stack(out).reshape(*batch_shape, channels, height, width)
