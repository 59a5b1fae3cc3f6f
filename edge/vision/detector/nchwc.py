"""The detector's NCHWc graph: the trained model rewritten for ONNX Runtime's blocked-channel kernels.

Training only (needs torch for the weights and onnx to write the graph); `edge.vision.detector.export`
writes this graph beside the plain one, and `edge.vision.detector.infer` chooses between them.

On x86-64, ONNX Runtime's CPU provider runs convolutions in a blocked layout, NCHWc (channels in
blocks of 8 with AVX2, 16 with AVX-512), wherever the graph allows it. ShuffleNetV2's channel
shuffle and split (reshape, transpose, gather) have no blocked kernel, nor does a concat of channel
counts off the block. So in the plain export every unit converts its tensors back to NCHW and then
forward again. On the 2-core AVX-512 development machine those reorders took a fifth of the run.

This graph computes the same function from the same weights, without any of them:

- BatchNorm is folded into the convolution before it.
- The shuffle becomes bookkeeping: every tensor carries a permutation (logical channel → physical
  channel), and the permutation goes into the weights of the convolutions that read the tensor, so
  the data is never moved.
- A stride-1 unit keeps its shortcut half where it is: ``y = keep(x) + branch(x)``.
  - The branch's first 1×1 reads all C channels, with zero weights on the kept ones.
  - Its last 1×1 writes all C channels, with zero weights on the kept ones.
  - ``keep`` is a depthwise 1×1 of zeros and ones.
  - ONNX Runtime fuses the sum into the convolution.
- Channel counts that are not a multiple of 16 (the 24-channel stem and stage-2 branches) get zero
  channels up to 32.
- Stage 2's first concat, 24 + 24 channels, becomes the sum of two zero-extended convolutions.
- Zero-extended weights are stored compactly: the non-zero slices, plus a Gather by constant
  indices. ONNX Runtime folds the Gather away when it opens the session, so the file is only a few
  per cent larger than the plain one.

The price is extra multiply-adds on zeros. Where ONNX Runtime has no blocked kernels, which is the
case in its aarch64 builds by default, that makes this graph slower than the plain one. That is
why both graphs ship.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import onnx
from numpy.typing import NDArray
from onnx import helper, numpy_helper
from torch import nn

from edge.vision.detector.model import ShuffleV2Block, YoloFastestV2

ALIGN = 16  # channel counts are padded to this: a whole AVX-512 block, two AVX2 blocks
OPSET = 17

Array = NDArray[np.float64]
Index = NDArray[np.int64]


def fold_batchnorm(conv: nn.Module, bn: nn.Module | None = None) -> tuple[Array, Array]:
    """Weights and bias of ``conv`` followed by ``bn`` in inference mode (running statistics)."""
    if not isinstance(conv, nn.Conv2d) or not (bn is None or isinstance(bn, nn.BatchNorm2d)):
        raise TypeError(f"expected Conv2d then BatchNorm2d, got {type(conv).__name__}, {type(bn).__name__}")
    w = conv.weight.detach().double().numpy().copy()
    b = conv.bias.detach().double().numpy().copy() if conv.bias is not None else np.zeros(w.shape[0])
    if bn is not None:
        assert bn.running_var is not None and bn.running_mean is not None
        scale = bn.weight.detach().double().numpy() / np.sqrt(bn.running_var.double().numpy() + bn.eps)
        w *= scale[:, None, None, None]
        b = (b - bn.running_mean.double().numpy()) * scale + bn.bias.detach().double().numpy()
    return w, b


def padded(n: int) -> int:
    """``n`` rounded up to whole blocks."""
    return -(-n // ALIGN) * ALIGN


def place(a: Array, index: Index, size: int, axis: int) -> Array:
    """``a`` zero-extended along ``axis`` to ``size``, its slices at positions ``index``."""
    shape = list(a.shape)
    shape[axis] = size
    out = np.zeros(shape)
    sel: list[slice | Index] = [slice(None)] * a.ndim
    sel[axis] = index
    out[tuple(sel)] = a
    return out


def inverse(perm: Index) -> Index:
    out = np.empty_like(perm)
    out[perm] = np.arange(len(perm))
    return out


@dataclass(frozen=True)
class Feature:
    """A tensor in the graph: its name, its physical width, and where each logical channel sits."""

    name: str
    width: int
    perm: Index  # logical channel l is physical channel perm[l]; other physical channels hold zeros


class _Builder:
    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._count = 0

    def fresh(self, prefix: str) -> str:
        self._count += 1
        return f"{prefix}_{self._count}"

    def constant(self, value: NDArray[np.generic], prefix: str) -> str:
        name = self.fresh(prefix)
        self.initializers.append(numpy_helper.from_array(value, name))
        return name

    def node(self, op: str, inputs: list[str], output: str | None = None, **attrs: Any) -> str:
        out = output or self.fresh(op.lower())
        self.nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        return out

    def weight(self, w: Array) -> str:
        """A convolution weight, stored as its non-zero slices plus constant Gathers if that is smaller."""
        source = w
        gathers: list[tuple[int, Index]] = []
        for axis in (0, 1):
            others = tuple(i for i in range(w.ndim) if i != axis)
            nonzero = np.flatnonzero(np.any(source != 0, axis=others))
            n = source.shape[axis]
            if len(nonzero) in (0, n):
                continue
            index = np.full(n, len(nonzero), np.int64)  # zero slices read the appended zero slice
            index[nonzero] = np.arange(len(nonzero))
            kept = np.take(source, nonzero, axis=axis)
            zero_shape = list(kept.shape)
            zero_shape[axis] = 1
            source = np.concatenate([kept, np.zeros(zero_shape)], axis=axis)
            gathers.append((axis, index))
        name = self.constant(source.astype(np.float32), "w")
        for axis, index in gathers:
            name = self.node("Gather", [name, self.constant(index.astype(np.int32), "idx")], axis=axis)
        return name

    def conv(self, x: str, w: Array, b: Array, *, stride: int = 1, group: int = 1, relu: bool = False) -> str:
        k = int(w.shape[2])
        out = self.node(
            "Conv",
            [x, self.weight(w), self.constant(b.astype(np.float32), "b")],
            kernel_shape=[k, k],
            strides=[stride, stride],
            pads=[k // 2] * 4,
            group=group,
            dilations=[1, 1],
        )
        return self.node("Relu", [out]) if relu else out


def _unit_stride2(g: _Builder, x: Feature, unit: ShuffleV2Block) -> Feature:
    """Projection branch and main branch side by side; the output's channels are in logical order."""
    assert unit.branch_proj is not None
    proj, main = unit.branch_proj, unit.branch_main
    cin = len(x.perm)
    w, b = fold_batchnorm(proj[0], proj[1])  # depthwise: weight and bias follow the channel
    h = g.conv(x.name, place(w, x.perm, x.width, 0), place(b, x.perm, x.width, 0), stride=2, group=x.width)
    wp, bp = fold_batchnorm(proj[2], proj[3])
    wp = place(wp, x.perm, x.width, 1)
    w1, b1 = fold_batchnorm(main[0], main[1])
    mid = w1.shape[0]
    mid_index, mid_width = np.arange(mid), padded(mid)
    w1 = place(place(w1, x.perm, x.width, 1), mid_index, mid_width, 0)
    m = g.conv(x.name, w1, place(b1, mid_index, mid_width, 0), relu=True)
    w2, b2 = fold_batchnorm(main[3], main[4])
    m = g.conv(
        m, place(w2, mid_index, mid_width, 0), place(b2, mid_index, mid_width, 0), stride=2, group=mid_width
    )
    w3, b3 = fold_batchnorm(main[5], main[6])
    w3 = place(w3, mid_index, mid_width, 1)
    cout = cin + w3.shape[0]
    if cin % ALIGN == 0:
        y = g.node("Concat", [g.conv(h, wp, bp, relu=True), g.conv(m, w3, b3, relu=True)], axis=1)
    else:  # a concat off the block has no blocked kernel: add two zero-extended halves instead
        first, second = np.arange(cin), np.arange(cin, cout)
        a = g.conv(h, place(wp, first, cout, 0), place(bp, first, cout, 0), relu=True)
        c = g.conv(m, place(w3, second, cout, 0), place(b3, second, cout, 0), relu=True)
        y = g.node("Add", [a, c])
    return Feature(y, cout, np.arange(cout))


def _unit_stride1(g: _Builder, x: Feature, unit: ShuffleV2Block) -> Feature:
    """Shortcut half kept in place, the branch reading and writing the other half."""
    c = len(x.perm)
    assert x.width == c, "stride-1 units follow a unit whose output has no padding"
    # The plain model's shuffle-and-split gives the shortcut the even logical channels and the
    # branch the odd ones (model._channel_split).
    kept, branch = x.perm[0::2], x.perm[1::2]
    main = unit.branch_main
    w1, b1 = fold_batchnorm(main[0], main[1])
    mid = w1.shape[0]
    mid_index, mid_width = np.arange(mid), padded(mid)
    h = g.conv(
        x.name,
        place(place(w1, branch, c, 1), mid_index, mid_width, 0),
        place(b1, mid_index, mid_width, 0),
        relu=True,
    )
    w2, b2 = fold_batchnorm(main[3], main[4])
    h = g.conv(h, place(w2, mid_index, mid_width, 0), place(b2, mid_index, mid_width, 0), group=mid_width)
    w3, b3 = fold_batchnorm(main[5], main[6])
    w3 = place(place(w3, mid_index, mid_width, 1), branch, c, 0)
    out = g.conv(h, w3, place(b3, branch, c, 0), relu=True)
    keep = np.zeros(c)
    keep[kept] = 1.0
    shortcut = g.conv(x.name, keep.reshape(c, 1, 1, 1), np.zeros(c), group=c)
    # Logical order after the unit: the shortcut's channels, then the branch's.
    return Feature(g.node("Add", [shortcut, out]), c, np.concatenate([kept, branch]))


def _backbone(g: _Builder, model: YoloFastestV2) -> tuple[Feature, Feature]:
    """The ShuffleNetV2 backbone from the "images" input: its stride-16 and stride-32 features."""
    bb = model.backbone
    w, b = fold_batchnorm(bb.first_conv[0], bb.first_conv[1])
    stem = w.shape[0]
    index = np.arange(stem)
    w, b = place(w, index, padded(stem), 0), place(b, index, padded(stem), 0)
    x = g.conv("images", w, b, stride=2, relu=True)
    x = g.node("MaxPool", [x], kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1])
    feat = Feature(x, padded(stem), index)
    stage_out: list[Feature] = []
    for stage in (bb.stage2, bb.stage3, bb.stage4):
        for unit in stage:
            assert isinstance(unit, ShuffleV2Block)
            feat = (_unit_stride2 if unit.branch_proj is not None else _unit_stride1)(g, feat, unit)
        stage_out.append(feat)
    return stage_out[1], stage_out[2]


def _fpn(g: _Builder, model: YoloFastestV2, c16: Feature, c32: Feature) -> tuple[str, str]:
    """The feature pyramid: the stride-16 and stride-32 maps the heads read."""
    fpn = model.fpn
    w, b = fold_batchnorm(fpn.conv1x1_32[0], fpn.conv1x1_32[1])
    s32 = g.conv(c32.name, place(w, c32.perm, c32.width, 1), b, relu=True)
    up = g.node(
        "Resize",
        [c32.name, "", g.constant(np.array([1, 1, 2, 2], np.float32), "scales")],
        mode="nearest",
        coordinate_transformation_mode="asymmetric",
        nearest_mode="floor",
    )
    cat = g.node("Concat", [up, c16.name], axis=1)
    w, b = fold_batchnorm(fpn.conv1x1_16[0], fpn.conv1x1_16[1])
    logical = np.concatenate([c32.perm, c32.width + c16.perm])  # torch concatenates upsampled c32, then c16
    s16 = g.conv(cat, place(w, logical, c32.width + c16.width, 1), b, relu=True)
    return s16, s32


def _heads(g: _Builder, model: YoloFastestV2, s16: str, s32: str, outputs: list[str]) -> None:
    """Each level's box, objectness and class outputs, NHWC, under the plain export's output names."""

    def head(x: str, layers: nn.Sequential) -> str:
        w, b = fold_batchnorm(layers[0], layers[1])
        x = g.conv(x, w, b, group=w.shape[0], relu=True)
        w, b = fold_batchnorm(layers[3], layers[4])
        return g.conv(x, w, b)

    fpn = model.fpn
    levels = ((s16, fpn.cls_head_16, fpn.reg_head_16), (s32, fpn.cls_head_32, fpn.reg_head_32))
    for (feature, cls_layers, reg_layers), out_name in zip(levels, outputs, strict=True):
        cls_feat, reg_feat = head(feature, cls_layers), head(feature, reg_layers)
        reg = g.node("Sigmoid", [g.conv(reg_feat, *fold_batchnorm(model.out_reg))])
        obj = g.node("Sigmoid", [g.conv(cls_feat, *fold_batchnorm(model.out_obj))])
        cls = g.node("Softmax", [g.conv(cls_feat, *fold_batchnorm(model.out_cls))], axis=1)
        nchw = g.node("Concat", [reg, obj, cls], axis=1)
        g.node("Transpose", [nchw], out_name, perm=[0, 2, 3, 1])


def build_nchwc_graph(model: YoloFastestV2, template: onnx.ModelProto) -> onnx.ModelProto:
    """The NCHWc graph of ``model`` (in inference mode), with ``template``'s inputs, outputs and metadata.

    ``template`` is the plain export of the same model; the two take and give identical tensors.
    """
    g = _Builder()
    c16, c32 = _backbone(g, model)
    s16, s32 = _fpn(g, model, c16, c32)
    _heads(g, model, s16, s32, [o.name for o in template.graph.output])
    graph = helper.make_graph(
        g.nodes,
        "bag_detector_nchwc",
        list(template.graph.input),
        list(template.graph.output),
        g.initializers,
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    proto.ir_version = template.ir_version
    proto.producer_name = template.producer_name
    proto.doc_string = f"{template.doc_string}; NCHWc graph of the same weights"
    for entry in template.metadata_props:
        proto.metadata_props.add(key=entry.key, value=entry.value)
    onnx.checker.check_model(proto)
    return proto
