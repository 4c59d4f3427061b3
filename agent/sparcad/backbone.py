"""Image encoder: ResNet-18/50 (our own few lines, no torchvision), a 4-level FPN and the dense depth head.

The FPN follows SparseDrive's neck: 1x1 lateral convolutions to the embedding width, a nearest-neighbour
top-down pathway and a 3x3 output convolution per level, giving strides 4, 8, 16 and 32. `separable`
makes the output convolutions depthwise 3x3 + pointwise 1x1 (the `small` config: the full 3x3 on the
stride-4 level alone would cost more than the whole reduced-width ResNet). The depth head is
SparseDrive's DenseDepthNet: a 1x1 convolution per level on the first three levels, `exp()` of its output,
scaled by the camera's focal length over an equal focal of 100 px so one head serves every camera.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F
from torch.nn.utils.fusion import fuse_conv_bn_eval

from agent.sparcad.ops import FeatureMaps

EQUAL_FOCAL = 100.0


def _conv_bn(c_in: int, c_out: int, kernel: int, stride: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
    ]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, c_in: int, width: int, stride: int) -> None:
        super().__init__()
        c_out = width * self.expansion
        self.body = nn.Sequential(_conv_bn(c_in, width, 3, stride), _conv_bn(width, c_out, 3, relu=False))
        self.shortcut = (
            _conv_bn(c_in, c_out, 1, stride, relu=False) if stride != 1 or c_in != c_out else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.shortcut(x), inplace=True)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, c_in: int, width: int, stride: int) -> None:
        super().__init__()
        c_out = width * self.expansion
        self.body = nn.Sequential(
            _conv_bn(c_in, width, 1),
            _conv_bn(width, width, 3, stride),
            _conv_bn(width, c_out, 1, relu=False),
        )
        self.shortcut = (
            _conv_bn(c_in, c_out, 1, stride, relu=False) if stride != 1 or c_in != c_out else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.shortcut(x), inplace=True)


_LAYOUT: dict[int, tuple[type[BasicBlock] | type[Bottleneck], tuple[int, int, int, int]]] = {
    18: (BasicBlock, (2, 2, 2, 2)),
    50: (Bottleneck, (3, 4, 6, 3)),
}


class ResNet(nn.Module):
    """ResNet with a base width (64 is the standard network); returns the four stage outputs."""

    def __init__(self, depth: int, width: int) -> None:
        super().__init__()
        if depth not in _LAYOUT:
            raise ValueError(f"ResNet depth {depth} is not one of {sorted(_LAYOUT)}")
        block, counts = _LAYOUT[depth]
        self.stem = nn.Sequential(_conv_bn(3, width, 7, stride=2), nn.MaxPool2d(3, stride=2, padding=1))
        stages = []
        c_in = width
        for i, count in enumerate(counts):
            stage_width = width * 2**i
            blocks = []
            for j in range(count):
                blocks.append(block(c_in, stage_width, stride=2 if (j == 0 and i > 0) else 1))
                c_in = stage_width * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        self.out_channels = tuple(width * 2**i * block.expansion for i in range(4))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs


class Conv1x1(nn.Linear):
    """A 1x1 convolution as a matrix product over channels-last pixels (the CPU's fast path; PyTorch's own
    1x1 convolution on channels-last input falls back to a slow kernel). Output stays channels-last."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

    def rows_into(self, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """The output's pixels as rows (N*H*W, C_out) written into out (no autograd): the product
        `forward` computes, without a copy into a table afterwards. x (N, C_in, H, W) channels-last."""
        return torch.addmm(
            self.bias, x.permute(0, 2, 3, 1).reshape(-1, self.in_features), self.weight.t(), out=out
        )


def add_upsampled(fine: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
    """fine + coarse upsampled to fine's size by nearest neighbour (F.interpolate's "nearest"), added into
    fine in place (the FPN's own lateral output, read by nothing else) and returned.

    When fine is exactly twice coarse's size (every level of the configs' image sizes) and channels-last,
    each coarse pixel is broadcast over its 2 x 2 block of fine pixels, without the upsampled map:
    F.interpolate is several times slower on channels-last maps.
    """
    n, c, h, w = coarse.shape
    if fine.shape[-2:] != (2 * h, 2 * w) or not fine.is_contiguous(memory_format=torch.channels_last):
        return fine.add_(F.interpolate(coarse, size=fine.shape[-2:], mode="nearest"))
    blocks = fine.permute(0, 2, 3, 1).view(n, h, 2, w, 2, c)
    blocks.add_(coarse.permute(0, 2, 3, 1)[:, :, None, :, None])
    return fine


class FPN(nn.Module):
    """Feature pyramid over the four ResNet stages, every level `dims` channels, as `FeatureMaps`."""

    def __init__(self, in_channels: tuple[int, ...], dims: int, separable: bool) -> None:
        super().__init__()
        self.dims, self.separable = dims, separable
        self.lateral = nn.ModuleList(Conv1x1(c, dims) for c in in_channels)
        self.output = nn.ModuleList(
            nn.Sequential(nn.Conv2d(dims, dims, 3, padding=1, groups=dims), Conv1x1(dims, dims))
            if separable
            else nn.Conv2d(dims, dims, 3, padding=1)
            for _ in in_channels
        )

    def forward(self, feats: list[torch.Tensor]) -> FeatureMaps:
        laterals = [conv(f) for conv, f in zip(self.lateral, feats, strict=True)]
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = add_upsampled(laterals[i - 1], laterals[i])
        if torch.is_grad_enabled() or not self.separable:
            return FeatureMaps([conv(f) for conv, f in zip(self.output, laterals, strict=True)])
        # Without autograd the pointwise convolutions write straight into the sampling table.
        rows = laterals[0].new_empty(sum(f.numel() for f in laterals) // self.dims, self.dims)
        maps, start = [], 0
        for conv, f in zip(self.output, laterals, strict=True):
            n, _, h, w = f.shape
            level = conv[1].rows_into(conv[0](f), rows[start : start + n * h * w])
            maps.append(level.view(n, h, w, -1).permute(0, 3, 1, 2))
            start += n * h * w
        return FeatureMaps(maps, rows)


class ImageEncoder(nn.Module):
    """ResNet + FPN applied to every camera image of the batch: (B*N, 3, H, W) -> 4 levels (B*N, C, h, w)
    (`FeatureMaps`)."""

    def __init__(self, depth: int, width: int, dims: int, separable: bool) -> None:
        super().__init__()
        self.backbone = ResNet(depth, width)
        self.neck = FPN(self.backbone.out_channels, dims, separable)

    def fold_batchnorm(self) -> None:
        """Fold every BatchNorm into its convolution (inference only: the folded module cannot train and
        its state dict no longer matches a checkpoint)."""
        for module in self.backbone.modules():
            if (
                isinstance(module, nn.Sequential)
                and len(module) >= 2
                and isinstance(module[1], nn.BatchNorm2d)
            ):
                module[0] = fuse_conv_bn_eval(module[0], module[1])
                module[1] = nn.Identity()

    def forward(self, images: torch.Tensor) -> FeatureMaps:
        return self.neck(self.backbone(images))


class DepthHead(nn.Module):
    """Dense depth on the first `levels` FPN levels (metres), normalised to an equal focal length."""

    def __init__(self, dims: int, levels: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(Conv1x1(dims, 1) for _ in range(levels))

    def forward(self, feats: list[torch.Tensor], focal: torch.Tensor) -> list[torch.Tensor]:
        """feats: FPN levels (B*N, C, h, w); focal: (B*N,) fx in pixels. Returns (B*N, h, w) per level."""
        scale = (focal / EQUAL_FOCAL)[:, None, None]
        return [layer(f)[:, 0].exp() * scale for layer, f in zip(self.layers, feats, strict=False)]
