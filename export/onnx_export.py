"""Checkpoint -> ONNX (policy, unrolled sampler, policy field, field table, field cells), with metadata, then verification.

The TorchScript exporter (``dynamo=False``) writes opset 17 directly (TensorRT 8.6 / JetPack
6.0). torch 2.13's dynamo exporter has no opset-17 implementations and its down-conversion
fails on Pad, so it serves opset >= 18 only (TensorRT 10 / JetPack 6.1+). Opset >= 20 is
refused (it renames GridSample's modes, which TensorRT silently turns into nearest); the opset
actually written is checked after every export.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch

from cfu.inference import ModelMetadata
from cfu.model import CFUSampler
from cfu.supervision.config import SupervisionConfig

from .graphs import CellsGraph, EncoderGraph, FieldGraph, HeadGraph, PolicyGraph, SamplerGraph, TableGraph
from .verify import onnx_opset

__all__ = ["ExportConfig", "export_checkpoint", "model_metadata", "zero_subnormals"]


@dataclass(frozen=True)
class ExportConfig:
    opset: int = field(default=17, metadata={"range": (13, 19)})  # see the module docstring
    steps: int = field(default=12, metadata={"range": (1, 200)})  # unrolled sampler steps (runtime horizon / dt)
    example_k: int = field(default=512, metadata={"range": (2, 65536)})
    max_k: int = field(default=65536, metadata={"range": (2, 1 << 20)})
    graphs: tuple[str, ...] = ("policy", "sampler", "field")
    exporter: str = field(default="auto", metadata={"choices": ("auto", "torchscript", "dynamo")})


def model_metadata(model: CFUSampler, supervision: SupervisionConfig, steps: int, graph: str) -> dict[str, str]:
    """The key/value pairs written to ``metadata_props`` (:class:`cfu.inference.ModelMetadata`); the
    table graph also carries the field head's decoder, the cells graph the decoder and the table
    layer (``table_weight (C, Hb * rank)``, ``table_bias (Hb * rank,)``), float32 values written exactly."""
    cfg = model.config

    def values(t: torch.Tensor) -> list:
        # repr of each float32 as a float64: parses back to the same float32.
        return t.detach().float().numpy().tolist()

    decoder = ""
    if graph in ("table", "cells"):
        layers = {"weight": values(model.decoder.weight), "bias": values(model.decoder.bias)}
        if graph == "cells":
            layers.update(table_weight=values(model.table_weight), table_bias=values(model.table_bias))
        decoder = json.dumps(layers)
    return ModelMetadata(
        graph=graph,
        head=cfg.head,
        action_bins_rad=tuple(round(float(v), 7) for v in supervision.actions_rad),
        cell_thresholds=(supervision.cell_xy_m, supervision.cell_xy_m, round(supervision.cell_theta_rad, 9)),
        train_speed_mps=supervision.speed_mps,
        train_dt_s=supervision.dt_s,
        train_horizon_s=round(supervision.horizon_s, 9),
        wheelbase_m=supervision.wheelbase_m,
        max_steer_rad=supervision.max_steer_rad,
        map_size=cfg.map_size,
        map_resolution_m=cfg.map_resolution_m,
        sampler_steps=steps,
        field_size=cfg.field_size,
        field_headings=cfg.field_headings,
        field_rank=cfg.field_rank,
        model_config=json.dumps(cfg.to_dict()),
        decoder=decoder,
    ).to_props()


def _set_metadata(m: onnx.ModelProto, meta: dict[str, str]) -> None:
    del m.metadata_props[:]
    for k, v in meta.items():
        entry = m.metadata_props.add()
        entry.key, entry.value = k, v
    m.producer_name = "cfu-onboard export-model"


def _declare_outputs(m: onnx.ModelProto, shapes: dict[str, tuple]) -> None:
    """Write the known output shapes into the graph (``"K"`` stays symbolic); strict shape
    inference in :mod:`export.verify` then proves the graph agrees with them."""
    for out in m.graph.output:
        if out.name not in shapes:
            continue
        dims = out.type.tensor_type.shape.dim
        del dims[:]
        for d in shapes[out.name]:
            dim = dims.add()
            if isinstance(d, str):
                dim.dim_param = d
            else:
                dim.dim_value = int(d)


def _export(
    module: torch.nn.Module,
    args: tuple,
    path: Path,
    inputs: list[str],
    outputs: dict[str, tuple],
    dynamic: dict[str, dict[int, str]],
    cfg: ExportConfig,
    meta: dict[str, str],
) -> None:
    """Export ``module`` to ``path``, check the opset written, declare the ``outputs``' shapes, add ``meta``."""
    exporter = cfg.exporter
    if exporter == "auto":
        exporter = "torchscript" if cfg.opset <= 17 else "dynamo"
    if exporter == "torchscript":
        torch.onnx.export(
            module, args, str(path), input_names=inputs, output_names=list(outputs), dynamic_axes=dynamic,
            opset_version=cfg.opset, dynamo=False, do_constant_folding=True,
        )
    else:
        dim = torch.export.Dim("K", min=2, max=cfg.max_k)
        shapes = {name: (dict.fromkeys(dynamic[name], dim) if name in dynamic else None) for name in inputs}
        torch.onnx.export(module, args, str(path), input_names=inputs, output_names=list(outputs), dynamic_shapes=shapes, opset_version=cfg.opset, dynamo=True)
    m = onnx.load(str(path))
    opset = onnx_opset(m)
    if opset != cfg.opset:
        raise RuntimeError(f"{path.name}: asked for opset {cfg.opset}, the exporter wrote {opset}")
    _declare_outputs(m, outputs)
    _set_metadata(m, meta)
    zero_subnormals(m)
    onnx.save(m, str(path))


def zero_subnormals(m: onnx.ModelProto) -> int:
    """Set every subnormal float32 initialiser value to zero (in place); returns how many.

    A trained network keeps some weights decayed to ~1e-39; on CPUs without flush-to-zero in
    the kernel (seen on an Intel Xeon with onnxruntime 1.32) one such conv runs ~30x slower,
    and ``session.set_denormal_as_zero`` alone did not help. Zero is within 1.2e-38 of each.
    """
    from onnx import numpy_helper

    tiny = np.finfo(np.float32).tiny
    changed = 0
    for init in m.graph.initializer:
        if init.data_type != onnx.TensorProto.FLOAT:
            continue
        a = numpy_helper.to_array(init)
        sub = (a != 0) & (np.abs(a) < tiny)
        if sub.any():
            a = np.where(sub, np.float32(0), a).astype(np.float32)
            init.CopyFrom(numpy_helper.from_array(a, init.name))
            changed += int(sub.sum())
    return changed


def export_checkpoint(model: CFUSampler, supervision: SupervisionConfig, out_dir: str | Path, cfg: ExportConfig = ExportConfig()) -> dict[str, Path]:
    """Export the requested graphs of ``model`` to ``out_dir``; returns ``{graph: path}``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    cfgm = model.config
    k = cfg.example_k
    sdf = torch.rand(1, cfgm.map_size, cfgm.map_size) * 2.0
    written: dict[str, Path] = {}
    with torch.no_grad():
        for graph in cfg.graphs:
            path = out / f"{graph}.onnx"
            a = cfgm.n_actions
            meta = model_metadata(model, supervision, cfg.steps, graph)
            if graph == "policy":
                states = torch.rand(k, 3) * torch.tensor([3.0, 3.0, 2 * math.pi]) - torch.tensor([0.0, 1.5, math.pi])
                _export(PolicyGraph(model), (sdf, states), path, ["sdf", "states"], {"probs": ("K", a)},
                        {"states": {0: "K"}, "probs": {0: "K"}}, cfg, meta)
            elif graph == "sampler":
                g = SamplerGraph.for_supervision(model, cfg.steps, supervision)
                args = (sdf, torch.rand(cfg.steps, k), torch.zeros(cfg.steps, k), torch.tensor([supervision.speed_mps]), torch.tensor([0.1]))
                _export(g, args, path, ["sdf", "uniforms", "jitter", "speed", "dt"],
                        {"steer": (cfg.steps, "K"), "poses": (3, cfg.steps + 1, "K")},
                        {"uniforms": {1: "K"}, "jitter": {1: "K"}, "steer": {1: "K"}, "poses": {2: "K"}}, cfg, meta)
            elif graph == "encoder":
                _export(EncoderGraph(model), (sdf,), path, ["sdf"],
                        {"features": (1, cfgm.feature_channels, cfgm.grid_size, cfgm.grid_size)}, {}, cfg, meta)
            elif graph == "head":
                if cfgm.head != "mlp":
                    continue
                feats = torch.rand(1, cfgm.feature_channels, cfgm.map_size, cfgm.map_size)
                states = torch.rand(k, 3) * 2.0
                _export(HeadGraph(model), (feats, states), path, ["features", "states"], {"probs": ("K", a)},
                        {"states": {0: "K"}, "probs": {0: "K"}}, cfg, meta)
            elif graph == "table":
                if cfgm.head != "field":
                    continue
                _, nr, _, nc = cfgm.field_crop
                meta = model_metadata(model, supervision, 0, graph)  # any horizon: the kernel loops
                _export(TableGraph(model), (sdf,), path, ["sdf"], {"table": (nr * nc * cfgm.field_headings, cfgm.field_rank)}, {}, cfg, meta)
            elif graph == "cells":
                if cfgm.head != "field":
                    continue
                _, nr, _, nc = cfgm.field_crop
                meta = model_metadata(model, supervision, 0, graph)  # any horizon: the kernel loops
                _export(CellsGraph(model), (sdf,), path, ["sdf"], {"cells": (nr * nc, cfgm.feature_channels)}, {}, cfg, meta)
            elif graph == "field":
                if cfgm.head != "field":
                    continue
                _, nr, _, nc = cfgm.field_crop
                _export(FieldGraph(model), (sdf,), path, ["sdf"], {"logits": (nr, nc, cfgm.field_headings, a)}, {}, cfg, meta)
            else:
                raise ValueError(f"unknown graph {graph!r} (policy, sampler, field, table, cells, encoder, head)")
            written[graph] = path
    return written


def load_for_export(checkpoint: str | Path) -> tuple[CFUSampler, SupervisionConfig, dict]:
    from cfu.train import load_checkpoint

    model, ckpt = load_checkpoint(checkpoint)
    return model, SupervisionConfig(**ckpt["supervision"]), ckpt

