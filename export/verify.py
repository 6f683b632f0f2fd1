"""Checks an exported model must pass before it goes to a Jetson (no GPU needed).

1. ``onnx.checker.check_model(full_check=True)`` and strict shape inference;
2. an operator allow-list for TensorRT (8.6-10): no Loop/If/Scan/Multinomial/Random*/CumSum/
   Mod/Round, GridSample only in bilinear/nearest mode at opset < 20, BatchNormalization in
   inference mode, opset <= the target, no dynamic dimension but the sample axis ``K``, no
   subnormal float32 weight (~30x slower convolutions on some CPUs; export zeroes them);
3. onnxruntime-vs-PyTorch parity: probabilities within ``atol`` and, for fixed uniforms, the
   same sampled action for at least ``min_agreement`` of the samples.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

__all__ = ["TRT_ALLOWED_OPS", "CheckReport", "check_graph", "count_subnormals", "parity"]

TRT_ALLOWED_OPS = frozenset(
    """Add Sub Mul Div Neg Abs Exp Log Sqrt Pow Reciprocal Sin Cos Tan Atan Floor Ceil Min Max Clip Relu Sigmoid Tanh
    Softmax LogSoftmax MatMul Gemm Conv ConvTranspose BatchNormalization MaxPool AveragePool GlobalAveragePool Pad
    Resize GridSample Gather GatherElements GatherND ScatterND Less Greater LessOrEqual GreaterOrEqual Equal Not And
    Or Where Cast Concat Split Slice Reshape Flatten Squeeze Unsqueeze Transpose Expand Tile Shape Size Constant
    ConstantOfShape Identity Range ReduceSum ReduceMean ReduceMax ReduceMin ArgMax ArgMin TopK""".split()
)
FORBIDDEN = {
    "Loop": "slow or buggy in TensorRT's ORT provider",
    "If": "slow or buggy in TensorRT's ORT provider",
    "Scan": "not supported",
    "Multinomial": "not supported by TensorRT",
    "RandomUniform": "seed ignored by TensorRT",
    "RandomNormal": "seed ignored by TensorRT",
    "RandomUniformLike": "seed ignored by TensorRT",
    "RandomNormalLike": "seed ignored by TensorRT",
    "CumSum": "becomes a loop with one iteration per element",
    "Mod": "float Mod is not TensorRT-safe",
}


@dataclass
class CheckReport:
    path: str
    opset: int
    ops: dict[str, int]
    inputs: dict[str, list]
    outputs: dict[str, list]
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _dims(value_info) -> list:
    return [d.dim_param or d.dim_value for d in value_info.type.tensor_type.shape.dim]


def onnx_opset(model: onnx.ModelProto) -> int:
    """The default-domain opset a model imports (-1 if none)."""
    return next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), -1)


def count_subnormals(model: onnx.ModelProto) -> int:
    """Non-zero float32 initialiser values below the smallest normal float32."""
    from onnx import numpy_helper

    tiny = np.finfo(np.float32).tiny
    total = 0
    for init in model.graph.initializer:
        if init.data_type == onnx.TensorProto.FLOAT:
            a = numpy_helper.to_array(init)
            total += int(((a != 0) & (np.abs(a) < tiny)).sum())
    return total


def check_graph(path: str | Path, max_opset: int = 18, dynamic_axes: tuple[str, ...] = ("K",)) -> CheckReport:
    """Static checks of one ONNX file; problems are listed, not raised."""
    path = Path(path)
    model = onnx.load(str(path))
    opset = onnx_opset(model)
    ops: dict[str, int] = {}
    for node in model.graph.node:
        ops[node.op_type] = ops.get(node.op_type, 0) + 1
    report = CheckReport(
        str(path), opset, dict(sorted(ops.items())),
        {i.name: _dims(i) for i in model.graph.input}, {o.name: _dims(o) for o in model.graph.output},
    )
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        report.problems.append(f"onnx.checker: {exc}")
    try:
        onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True, data_prop=True)
    except Exception as exc:  # onnx raises InferenceError and friends
        report.problems.append(f"strict shape inference: {exc}")
    if opset > max_opset:
        report.problems.append(f"opset {opset} > {max_opset} (TensorRT target)")
    for op in ops:
        if op in FORBIDDEN:
            report.problems.append(f"operator {op}: {FORBIDDEN[op]}")
        elif op not in TRT_ALLOWED_OPS:
            report.problems.append(f"operator {op} is not on the TensorRT allow-list")
    for node in model.graph.node:
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type == "GridSample":
            mode = attrs.get("mode", b"bilinear")
            mode = mode.decode() if isinstance(mode, bytes) else mode
            if opset >= 20 or mode not in ("bilinear", "nearest"):
                report.problems.append(f"GridSample mode {mode!r} at opset {opset} (TensorRT falls back to nearest)")
        if node.op_type == "BatchNormalization" and attrs.get("training_mode", 0) != 0:
            report.problems.append("BatchNormalization in training mode (export after model.eval())")
    n_sub = count_subnormals(model)
    if n_sub:
        report.problems.append(f"{n_sub} subnormal float32 initialiser values (zero them: export.onnx_export.zero_subnormals)")
    for name, dims in {**report.inputs, **report.outputs}.items():
        for d in dims:
            if isinstance(d, str) and d not in dynamic_axes:
                report.problems.append(f"{name}: dynamic dimension '{d}' (only {list(dynamic_axes)} may be dynamic)")
            if d == 0:
                report.problems.append(f"{name}: unknown dimension")
    return report


def parity(model, supervision, paths: dict[str, Path], k: int = 2048, seed: int = 0, atol: float = 1e-4) -> dict:
    """onnxruntime vs PyTorch on random SDFs and states; returns the measured agreement."""
    import torch

    from cfu.inference import SessionConfig, make_session

    from .graphs import CellsGraph, EncoderGraph, FieldGraph, HeadGraph, PolicyGraph, SamplerGraph, TableGraph

    rng = np.random.default_rng(seed)
    cfg = model.config
    occ = rng.random((cfg.map_size, cfg.map_size)) < 0.02
    from cfu.grid import signed_distance

    sdf = signed_distance(occ, cfg.map_resolution_m)[None].astype(np.float32)
    out: dict[str, dict] = {}

    def onnx_run(graph: str, feeds: dict) -> np.ndarray:
        return make_session(paths[graph], SessionConfig(providers=("CPUExecutionProvider",))).run(feeds)[0]

    def compare(graph: str, ref: np.ndarray, got: np.ndarray, tol: float = atol) -> None:
        diff = float(np.abs(ref - got).max())
        out[graph] = {"max_abs_diff": diff, "ok": bool(diff <= tol)}

    def states() -> np.ndarray:
        return np.c_[rng.uniform(-1.0, 3.0, k), rng.uniform(-3.0, 3.0, k), rng.uniform(-math.pi, math.pi, k)].astype(np.float32)

    with torch.no_grad():
        if "policy" in paths:
            st = states()
            compare("policy", PolicyGraph(model)(torch.from_numpy(sdf), torch.from_numpy(st)).numpy(), onnx_run("policy", {"sdf": sdf, "states": st}))
        if "encoder" in paths:
            ref = EncoderGraph(model)(torch.from_numpy(sdf)).numpy()
            # Features are unnormalised: the tolerance scales with their magnitude.
            compare("encoder", ref, onnx_run("encoder", {"sdf": sdf}), atol * max(1.0, float(np.abs(ref).max())))
            if "head" in paths:
                st = states()
                compare("head", HeadGraph(model)(torch.from_numpy(ref), torch.from_numpy(st)).numpy(), onnx_run("head", {"features": ref, "states": st}))
        # The graphs the compiled sampler reads: their output (unnormalised: the tolerance scales
        # with its magnitude) and the layers their metadata carries for the kernel, exactly.
        for name, graph, keys, flag in (("table", TableGraph, ("weight", "bias"), "decoder_exact"),
                                        ("cells", CellsGraph, ("weight", "bias", "table_weight", "table_bias"), "layers_exact")):
            if name not in paths:
                continue
            layers = [(key, getattr(model.decoder, key) if key in ("weight", "bias") else getattr(model, key)) for key in keys]
            ref = graph(model)(torch.from_numpy(sdf)).numpy()
            compare(name, ref, onnx_run(name, {"sdf": sdf}), atol * max(1.0, float(np.abs(ref).max())))
            info = make_session(paths[name], SessionConfig(providers=("CPUExecutionProvider",)))
            assert info.metadata is not None, f"{paths[name]}: no metadata"
            meta = json.loads(info.metadata.decoder)
            exact = all(np.array_equal(np.asarray(meta[key], np.float32), v.detach().numpy()) for key, v in layers)
            out[name].update({flag: exact, "ok": out[name]["ok"] and exact})
        if "field" in paths:
            compare("field", FieldGraph(model)(torch.from_numpy(sdf)).numpy(), onnx_run("field", {"sdf": sdf}))
        if "sampler" in paths:
            info = make_session(paths["sampler"], SessionConfig(providers=("CPUExecutionProvider",)))
            assert info.metadata is not None, f"{paths['sampler']}: no metadata"
            steps = info.metadata.sampler_steps
            g = SamplerGraph.for_supervision(model, steps, supervision)
            u = rng.random((steps, k), dtype=np.float32)
            j = np.zeros((steps, k), np.float32)
            speed, dt = np.array([2.0], np.float32), np.array([0.1], np.float32)
            ref_steer, ref_poses = (t.numpy() for t in g(torch.from_numpy(sdf), torch.from_numpy(u), torch.from_numpy(j), torch.from_numpy(speed), torch.from_numpy(dt)))
            steer, poses = info.run({"sdf": sdf, "uniforms": u, "jitter": j, "speed": speed, "dt": dt})
            same = np.isclose(steer, ref_steer, atol=1e-6).all(axis=0)  # (T, K): per sample
            first = np.isclose(steer[0], ref_steer[0], atol=1e-6)
            pose_err = np.abs(poses - ref_poses).max(axis=(0, 1))  # (3, T + 1, K)
            out["sampler"] = {
                "sequence_agreement": float(same.mean()),
                "first_action_agreement": float(first.mean()),
                "pose_max_abs_diff_m_agreeing": float(pose_err[same].max()) if same.any() else None,
                "ok": bool(same.mean() >= 0.999 and (not same.any() or pose_err[same].max() <= 1e-4)),
            }
            if cfg.head == "field":
                # The graph clips centred logits before exp; on this map none may come near the clip.
                table = model.encode(torch.from_numpy(sdf))
                centred = float((table @ g.centred_decoder.t() + g.centred_bias.t()).max())
                out["sampler"].update(max_centred_logit=centred, logit_clip=g.logit_clip)
                out["sampler"]["ok"] = out["sampler"]["ok"] and centred < g.logit_clip
    return out
