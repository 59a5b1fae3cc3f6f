"""The shipped plain ONNX graph back to the torch model's weights, to fine-tune from.  Needs torch, onnx.

The plain graph is ``torch.onnx.export`` of `edge.vision.detector.model.YoloFastestV2` in eval mode,
which folds each BatchNorm into the convolution before it: the graph holds W·γ/σ and β − γμ/σ, and
the BatchNorm's own four tensors are gone.  Each Conv node is named by the scope of its module
(``/backbone/stage2/stage2.0/branch_main/branch_main.0/Conv`` is ``backbone.stage2.0.branch_main.0``),
so every convolution gets its folded weight back, and the BatchNorm after it becomes the identity plus
the folded bias (mean 0, variance 1 − ε, γ 1, β the bias): in eval mode the torch model computes what
the graph computes.

Training normalises with each batch's statistics, not the running ones, so a model whose BatchNorms
are identities would start fine-tuning as a different function.  `calibrate_batchnorm` sets each
BatchNorm's statistics to those of its input on real training images and its γ, β so that the eval
function is unchanged (γ = σ, β = bias + mean): a training batch then normalises to nearly what eval does.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from numpy.typing import NDArray
from onnx import numpy_helper
from torch import nn

from edge.errors import EdgeError
from edge.vision.detector.decode import METADATA_KEY, ModelSpec
from edge.vision.detector.model import YoloFastestV2

CONVERT_TOLERANCE = 1e-4  # largest difference from ONNX Runtime allowed in any activated output (0..1)


class ConvertError(EdgeError, ValueError):
    """An ONNX file is not a plain export of this detector's architecture."""


def _module_path(node_name: str, modules: set[str]) -> str:
    """``/backbone/stage2/stage2.0/branch_proj/branch_proj.0/Conv`` → ``backbone.stage2.0.branch_proj.0``.

    A module called twice (the output convolutions serve both levels) has ``_1`` on its second scope,
    so ``out_reg_1`` is ``out_reg`` when the model has no module of that name."""
    scopes = node_name.strip("/").split("/")[:-1]
    path = ".".join(scope.rsplit(".", 1)[-1] for scope in scopes)
    if path not in modules:
        path = re.sub(r"_\d+$", "", path)
    return path


def _batchnorm_after(model: nn.Module, conv_path: str) -> tuple[str, nn.BatchNorm2d] | None:
    """The BatchNorm that follows the convolution at ``conv_path`` in its Sequential, if any."""
    parent_path, _, index = conv_path.rpartition(".")
    if not index.isdigit():
        return None
    parent = model.get_submodule(parent_path)
    nxt = int(index) + 1
    if isinstance(parent, nn.Sequential) and nxt < len(parent):
        module = parent[nxt]
        if isinstance(module, nn.BatchNorm2d):
            return f"{parent_path}.{nxt}", module
    return None


def _running(bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """A BatchNorm's running mean and variance (every BatchNorm of the model tracks them)."""
    assert bn.running_mean is not None and bn.running_var is not None
    return bn.running_mean, bn.running_var


def onnx_to_model(path: str | Path) -> tuple[YoloFastestV2, NDArray[np.float32]]:
    """The torch model whose eval forward is the plain graph at ``path``, and the graph's anchors."""
    path = Path(path)
    try:
        proto = onnx.load(str(path))
    except Exception as exc:  # onnx raises protobuf decode errors of its own
        raise ConvertError(f"{path}: not a readable ONNX file ({type(exc).__name__}: {exc})") from None
    meta = {p.key: p.value for p in proto.metadata_props}
    if METADATA_KEY not in meta:
        raise ConvertError(f"{path}: no {METADATA_KEY!r} metadata; not an export of `edge train detector`")
    spec = ModelSpec.from_json(meta[METADATA_KEY], str(path))
    inits = {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer}
    model = YoloFastestV2(num_classes=len(spec.classes), anchors_per_level=spec.anchors_per_level)
    convs = {name: m for name, m in model.named_modules() if isinstance(m, nn.Conv2d)}
    state = {k: v.clone() for k, v in model.state_dict().items()}
    found: set[str] = set()
    for node in proto.graph.node:
        if node.op_type != "Conv":
            continue
        conv_path = _module_path(node.name, set(convs))
        if conv_path not in convs:
            raise ConvertError(f"{path}: Conv node {node.name!r} has no module {conv_path!r} in the model")
        if len(node.input) != 3 or node.input[1] not in inits or node.input[2] not in inits:
            raise ConvertError(f"{path}: Conv node {node.name!r} has no constant weight and bias")
        weight, bias = inits[node.input[1]], inits[node.input[2]]
        if tuple(weight.shape) != tuple(convs[conv_path].weight.shape):
            raise ConvertError(
                f"{path}: {node.name!r} weight {list(weight.shape)} does not fit {conv_path} "
                f"{list(convs[conv_path].weight.shape)}"
            )
        if conv_path in found:  # a second call of a shared module: the same weights again
            if not np.array_equal(state[f"{conv_path}.weight"].numpy(), weight):
                raise ConvertError(
                    f"{path}: {node.name!r} has other weights than the first call of {conv_path}"
                )
            continue
        state[f"{conv_path}.weight"] = torch.from_numpy(weight.copy())
        bn = _batchnorm_after(model, conv_path)
        if bn is None:
            state[f"{conv_path}.bias"] = torch.from_numpy(bias.copy())
        else:
            bn_path, module = bn
            state[f"{bn_path}.weight"] = torch.ones_like(module.weight)
            state[f"{bn_path}.bias"] = torch.from_numpy(bias.copy())
            mean, var = _running(module)
            state[f"{bn_path}.running_mean"] = torch.zeros_like(mean)
            state[f"{bn_path}.running_var"] = torch.full_like(var, 1.0 - module.eps)
        found.add(conv_path)
    missing = sorted(set(convs) - found)
    if missing:
        raise ConvertError(
            f"{path}: no Conv node for {len(missing)} modules of the model ({missing[0]}, ...)"
        )
    model.load_state_dict(state)
    model.eval()
    return model, spec.anchors_px


@torch.no_grad()
def calibrate_batchnorm(model: YoloFastestV2, images: NDArray[np.uint8], batch_size: int = 32) -> None:
    """Give every BatchNorm its input's statistics on ``images`` (N, S, S, 3) without changing what
    the model computes in eval mode: mean m, variance v, γ = √(v + ε'), β = β_old + (m − μ_old)·γ_old/σ_old.

    ε' is the module's ε; σ_old is √(var_old + ε).  In eval mode BN(y) = (y − m)·γ/√(v + ε) + β, which is
    the old (y − μ_old)·γ_old/σ_old + β_old only when γ_old/σ_old = 1 — true of `onnx_to_model`'s
    identities, and checked here, so this is for a converted model only."""
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    sums: dict[int, list[torch.Tensor]] = {id(m): [] for m in bns}
    hooks = []
    for m in bns:
        gain = m.weight / torch.sqrt(_running(m)[1] + m.eps)
        if not torch.allclose(gain, torch.ones_like(gain), atol=1e-5):
            raise ConvertError("calibrate_batchnorm needs a converted model (BatchNorms with unit gain)")

        def hook(mod: nn.Module, inputs: tuple[torch.Tensor, ...], _out: Any) -> None:
            x = inputs[0].double()
            sums[id(mod)].append(torch.stack([x.mean((0, 2, 3)), (x * x).mean((0, 2, 3))]) * x.shape[0])

        hooks.append(m.register_forward_hook(hook))
    was_training, was_export = model.training, model.export
    model.eval()
    try:
        for start in range(0, len(images), batch_size):
            x = torch.from_numpy(images[start : start + batch_size]).permute(0, 3, 1, 2).float().div_(255.0)
            model(x)
    finally:
        for h in hooks:
            h.remove()
        model.train(was_training)
        model.export = was_export
    n = float(len(images))
    for m in bns:
        mean, sq = (torch.stack(sums[id(m)]).sum(0) / n).unbind(0)
        var = (sq - mean * mean).clamp(min=1e-6)
        running_mean, running_var = _running(m)
        old_mean = running_mean.double()
        running_mean.copy_(mean.float())
        running_var.copy_(var.float())
        m.bias.add_((mean - old_mean).float())
        m.weight.copy_(torch.sqrt(var + m.eps).float())


def write_checkpoint(
    model: YoloFastestV2, anchors_px: NDArray[np.float32], path: str | Path, source: str
) -> Path:
    """A checkpoint `edge train detector --init` and `edge train export` read."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "model": model.state_dict(),
            "anchors_px": np.asarray(anchors_px, np.float32).tolist(),
            "epoch": 0,
            "val_map50": float("nan"),
            "config": {"converted_from": source},
        },
        path,
    )
    return path


def check_against_onnx(model: YoloFastestV2, path: str | Path, inputs: NDArray[np.float32]) -> float:
    """The largest difference between ``model`` (eval, activated) and ONNX Runtime on the plain graph
    at ``path`` over ``inputs`` (N, 3, S, S); `ConvertError` past `CONVERT_TOLERANCE`."""
    import onnxruntime as ort

    from edge.vision.detector.export import torch_outputs

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    worst = 0.0
    for x in inputs:
        want = session.run(None, {name: x[None]})
        got = torch_outputs(model, np.ascontiguousarray(x[None]))
        for a, b in zip(want, got, strict=True):
            worst = max(worst, float(np.max(np.abs(np.asarray(a) - b))))
    if worst > CONVERT_TOLERANCE:
        raise ConvertError(
            f"{path}: the converted model differs from ONNX Runtime by {worst:.2e} "
            f"(> {CONVERT_TOLERANCE:.0e})"
        )
    return worst


def describe(path: str | Path) -> str:
    """One line naming what a converted checkpoint came from (for the model card)."""
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    spec = json.loads(meta.get(METADATA_KEY, "{}"))
    return f"{path} (classes {spec.get('classes')}, anchors {spec.get('anchors_px')})"
