"""Yolo-FastestV2 in PyTorch: ShuffleNetV2 backbone, light FPN, two decoupled heads.  Training only.

Layout follows the published architecture (dog-qiuqiu/Yolo-FastestV2, used by Guo et al. 2023):
stage channels 24 → 48 → 96 → 192 with 4 / 8 / 4 blocks; a 72-channel FPN of depthwise 5×5 heads
on strides 16 and 32; 3 anchors per level, 4 box values and 1 objectness per anchor, and class
scores shared by the anchors of a cell.  With ``export=True`` the forward pass applies sigmoid /
softmax and returns one NHWC tensor per level, the layout `edge.vision.detector.infer` decodes.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from edge.vision.detector.spec import ANCHORS_PER_LEVEL, CLASSES, INPUT_SIZE_PX, STRIDES

STAGE_CHANNELS = (24, 48, 96, 192)
STAGE_REPEATS = (4, 8, 4)
FPN_CHANNELS = 72


def _channel_split(x: Tensor) -> tuple[Tensor, Tensor]:
    """ShuffleNetV2's channel shuffle, expressed as the split of interleaved channel pairs."""
    b, c, h, w = x.shape
    x = x.reshape(b * c // 2, 2, h * w).permute(1, 0, 2).reshape(2, -1, c // 2, h, w)
    return x[0], x[1]


class ShuffleV2Block(nn.Module):
    """A ShuffleNetV2 unit: stride 1 keeps half the channels as a shortcut; stride 2 halves the map."""

    def __init__(self, in_ch: int, out_ch: int, mid_ch: int, stride: int) -> None:
        super().__init__()
        self.stride = stride
        main_out = out_ch - in_ch
        self.branch_main = nn.Sequential(
            nn.Conv2d(in_ch, mid_ch, 1, 1, 0, bias=False),
            nn.BatchNorm2d(mid_ch),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid_ch, mid_ch, 3, stride, 1, groups=mid_ch, bias=False),
            nn.BatchNorm2d(mid_ch),
            nn.Conv2d(mid_ch, main_out, 1, 1, 0, bias=False),
            nn.BatchNorm2d(main_out),
            nn.ReLU(inplace=True),
        )
        self.branch_proj: nn.Sequential | None = None
        if stride == 2:
            self.branch_proj = nn.Sequential(
                nn.Conv2d(in_ch, in_ch, 3, stride, 1, groups=in_ch, bias=False),
                nn.BatchNorm2d(in_ch),
                nn.Conv2d(in_ch, in_ch, 1, 1, 0, bias=False),
                nn.BatchNorm2d(in_ch),
                nn.ReLU(inplace=True),
            )

    def forward(self, x: Tensor) -> Tensor:
        if self.branch_proj is None:
            shortcut, rest = _channel_split(x)
            return torch.cat((shortcut, self.branch_main(rest)), 1)
        return torch.cat((self.branch_proj(x), self.branch_main(x)), 1)


class ShuffleNetV2(nn.Module):
    """The backbone; returns the stride-16 (96 ch) and stride-32 (192 ch) feature maps."""

    def __init__(self) -> None:
        super().__init__()
        first = STAGE_CHANNELS[0]
        self.first_conv = nn.Sequential(
            nn.Conv2d(3, first, 3, 2, 1, bias=False), nn.BatchNorm2d(first), nn.ReLU(inplace=True)
        )
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        stages: list[nn.Sequential] = []
        in_ch = first
        for repeats, out_ch in zip(STAGE_REPEATS, STAGE_CHANNELS[1:], strict=True):
            blocks: list[nn.Module] = [ShuffleV2Block(in_ch, out_ch, out_ch // 2, stride=2)]
            blocks += [ShuffleV2Block(out_ch // 2, out_ch, out_ch // 2, stride=1) for _ in range(repeats - 1)]
            stages.append(nn.Sequential(*blocks))
            in_ch = out_ch
        self.stage2, self.stage3, self.stage4 = stages

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x = self.maxpool(self.first_conv(x))
        c2 = self.stage3(self.stage2(x))
        c3 = self.stage4(c2)
        return c2, c3


def _conv1x1(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, 1, 1, 0, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True)
    )


def _dw5x5_head(ch: int) -> nn.Sequential:
    """Depthwise 5×5 then pointwise: the light FPN's only spatial context beyond the backbone."""
    return nn.Sequential(
        nn.Conv2d(ch, ch, 5, 1, 2, groups=ch, bias=False),
        nn.BatchNorm2d(ch),
        nn.ReLU(inplace=True),
        nn.Conv2d(ch, ch, 1, 1, 0, bias=False),
        nn.BatchNorm2d(ch),
    )


class LightFPN(nn.Module):
    """Stride-32 features, and stride-16 features fused with the upsampled stride-32 map."""

    def __init__(self) -> None:
        super().__init__()
        c16, c32 = STAGE_CHANNELS[2], STAGE_CHANNELS[3]
        self.conv1x1_16 = _conv1x1(c16 + c32, FPN_CHANNELS)
        self.conv1x1_32 = _conv1x1(c32, FPN_CHANNELS)
        self.cls_head_16 = _dw5x5_head(FPN_CHANNELS)
        self.reg_head_16 = _dw5x5_head(FPN_CHANNELS)
        self.cls_head_32 = _dw5x5_head(FPN_CHANNELS)
        self.reg_head_32 = _dw5x5_head(FPN_CHANNELS)

    def forward(self, c2: Tensor, c3: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        s32 = self.conv1x1_32(c3)
        s16 = self.conv1x1_16(torch.cat((F.interpolate(c3, scale_factor=2.0, mode="nearest"), c2), 1))
        return self.cls_head_16(s16), self.reg_head_16(s16), self.cls_head_32(s32), self.reg_head_32(s32)


class YoloFastestV2(nn.Module):
    """The detector.  Raw outputs for training; with ``export=True`` activated NHWC maps for ONNX."""

    def __init__(self, num_classes: int = len(CLASSES), anchors_per_level: int = ANCHORS_PER_LEVEL) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.anchors_per_level = anchors_per_level
        self.export = False
        self.backbone = ShuffleNetV2()
        self.fpn = LightFPN()
        # One set of output convolutions serves both levels, as in the reference design.
        self.out_reg = nn.Conv2d(FPN_CHANNELS, 4 * anchors_per_level, 1, 1, 0, bias=True)
        self.out_obj = nn.Conv2d(FPN_CHANNELS, anchors_per_level, 1, 1, 0, bias=True)
        self.out_cls = nn.Conv2d(FPN_CHANNELS, num_classes, 1, 1, 0, bias=True)
        # Start objectness at the prior of a few objects per image (YOLOv5's init) so the
        # thousand empty anchors do not swamp the first steps.
        cells = (INPUT_SIZE_PX // STRIDES[0]) ** 2
        assert self.out_obj.bias is not None
        nn.init.constant_(self.out_obj.bias, math.log(4.0 / cells))

    def forward(self, x: Tensor) -> list[Tensor]:
        c2, c3 = self.backbone(x)
        cls16, reg16, cls32, reg32 = self.fpn(c2, c3)
        outs: list[Tensor] = []
        for cls_feat, reg_feat in ((cls16, reg16), (cls32, reg32)):
            reg = self.out_reg(reg_feat)
            obj = self.out_obj(cls_feat)  # objectness shares the class branch's features
            cls = self.out_cls(cls_feat)
            if self.export:
                reg, obj, cls = reg.sigmoid(), obj.sigmoid(), F.softmax(cls, dim=1)
            outs.append(torch.cat((reg, obj, cls), 1).permute(0, 2, 3, 1).contiguous())
        return outs


def count_parameters(model: nn.Module) -> int:
    """Trainable parameter count."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
