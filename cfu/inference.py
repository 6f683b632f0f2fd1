"""onnxruntime on the robot path: one session factory, model metadata checks, ONNX samplers.

No torch here. :func:`make_session` is the single place sessions are made (runtime, latency
benchmark, evaluation): providers TensorRT -> CUDA -> CPU as available, explicit thread counts,
and a real warm-up inference that proves which provider actually runs (the list of available
providers is fixed at compile time and says nothing about the machine).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import jit
from .dynamics import BicycleParams
from .kernels.sampling import FieldTableKernel, warm_up
from .samplers import FieldPolicy, PolicySampler, Rollouts, SampleRequest, standard_normal

__all__ = [
    "SessionConfig",
    "SessionInfo",
    "ModelMetadata",
    "ModelMismatch",
    "MODEL_VERSION",
    "make_session",
    "OnnxSampler",
    "TableSampler",
    "TABLE_FILE",
    "CELLS_FILE",
    "onnx_field_sampler",
    "default_model_dir",
]

log = logging.getLogger(__name__)
F32 = np.float32
PREFERRED_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")


def default_model_dir() -> Path:
    """The shipped default model (inside the package, so a plain install has it)."""
    return Path(__file__).resolve().parent / "models" / "default"


@dataclass(frozen=True)
class SessionConfig:
    providers: tuple[str, ...] = PREFERRED_PROVIDERS  # onnxruntime execution providers, in order of preference (the first that runs is used)
    intra_op_threads: int = field(default=2, metadata={"range": (0, 256)})  # onnxruntime threads inside an operator (0: onnxruntime decides)
    inter_op_threads: int = field(default=1, metadata={"range": (0, 256)})  # threads across operators
    allow_spinning: bool = False  # the control loop shares its cores with the drivers
    trt_fp16: bool = True  # TensorRT builds the engine in FP16
    trt_engine_cache_dir: str = ""  # "" = next to the model, in <model>.trt_cache
    trt_max_workspace_bytes: int = field(default=1 << 30, metadata={"range": (1 << 20, None)})  # TensorRT's build workspace
    # TensorRT builds an engine for the shapes it has seen: declare the sample axis' range and warm
    # up at the size the controller uses, so no engine is rebuilt inside a control cycle.
    min_k: int = field(default=64, metadata={"range": (1, 1 << 20)})
    opt_k: int = field(default=1024, metadata={"range": (1, 1 << 20)})
    max_k: int = field(default=4096, metadata={"range": (1, 1 << 20)})


class ModelMismatch(ValueError):
    """A model's metadata disagrees with the configuration; the message names the field."""


#: The layout of the graphs this runtime can run; ``export-model`` writes it, every load checks it.
MODEL_VERSION = "cfu-onboard/3"  # 3: nearest heading bin, no repeated bin row


@dataclass(frozen=True)
class ModelMetadata:
    """The ``metadata_props`` of an exported graph: one class writes them (``export-model``) and
    reads them back (the runtime), so the two lists cannot drift. Every value is a string in
    the file (JSON for the tuples)."""

    graph: str
    head: str
    action_bins_rad: tuple[float, ...]
    cell_thresholds: tuple[float, float, float]
    train_speed_mps: float
    train_dt_s: float
    train_horizon_s: float
    wheelbase_m: float
    max_steer_rad: float
    map_size: int
    map_resolution_m: float
    sampler_steps: int
    field_size: int
    field_headings: int
    field_rank: int
    model_config: str  # JSON of cfu.model.ModelConfig
    model_version: str = MODEL_VERSION
    #: The field head's decoder, JSON ``{"weight": (A, rank), "bias": (A,)}``, and in the cells graph
    #: also its table layer (``table_weight``, ``table_bias``): the table and cells graphs' only (their
    #: kernel computes and decodes the rows); "" in the other graphs, absent from graphs written before.
    decoder: str = ""

    def to_props(self) -> dict[str, str]:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = json.dumps(list(v)) if isinstance(v, tuple) else str(v)
        return out

    @classmethod
    def from_props(cls, props: dict[str, str], source: str = "model") -> ModelMetadata:
        version = props.get("model_version")
        if version != MODEL_VERSION:
            raise ModelMismatch(f"{source}: model_version is {version!r}, this runtime runs {MODEL_VERSION!r} "
                                "(re-export the checkpoint with this version's export-model)")
        values: dict[str, Any] = {}
        try:
            for f in fields(cls):
                if f.name not in props and f.default is not MISSING:
                    continue  # a field added later, with a default
                raw = props[f.name]
                kind = str(f.type)
                if kind.startswith("tuple"):
                    values[f.name] = tuple(float(v) for v in json.loads(raw))
                elif kind == "float":
                    values[f.name] = float(raw)
                elif kind == "int":
                    values[f.name] = int(raw)
                else:
                    values[f.name] = raw
            meta = cls(**values)
        except KeyError as exc:
            raise ModelMismatch(f"{source}: metadata has no '{exc.args[0]}' (was it written by export-model?)") from exc
        except (ValueError, TypeError) as exc:
            raise ModelMismatch(f"{source}: malformed metadata ({exc})") from exc
        if len(meta.cell_thresholds) != 3 or len(meta.action_bins_rad) < 2:
            raise ModelMismatch(f"{source}: malformed metadata (cell_thresholds or action_bins_rad)")
        return meta

    def check(self, source: str = "model", **expected) -> None:
        """Refuse a model whose metadata differs from ``expected`` (``field=value`` pairs)."""
        for key, want in expected.items():
            have = getattr(self, key)
            if isinstance(want, float) or isinstance(have, float):
                ok = math.isclose(float(have), float(want), rel_tol=1e-4, abs_tol=1e-9)
            else:
                ok = have == want
            if not ok:
                raise ModelMismatch(f"{source}: metadata field '{key}' is {have!r}, the configuration needs {want!r}")


@dataclass
class SessionInfo:
    session: Any  # an onnxruntime.InferenceSession (onnxruntime ships no types)
    provider: str
    providers_tried: tuple[str, ...]
    intra_op_threads: int
    warmup_ms: float
    metadata: ModelMetadata | None
    path: Path

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str] | None = None):
        return self.session.run(outputs, feeds)


def _profile(session_inputs, k: int) -> str:
    """A TensorRT shape-profile string, e.g. ``uniforms:1024x12,jitter:1024x12``."""
    parts = []
    for inp in session_inputs:
        if any(not isinstance(d, int) for d in inp.shape):
            parts.append(inp.name + ":" + "x".join(str(d if isinstance(d, int) else k) for d in inp.shape))
    return ",".join(parts)


def _dummy_feeds(session, k: int = 8) -> dict[str, np.ndarray]:
    feeds = {}
    for inp in session.get_inputs():
        shape = [d if isinstance(d, int) else k for d in inp.shape]
        if inp.name in ("speed",):
            feeds[inp.name] = np.full(shape, 1.0, F32)
        elif inp.name in ("dt",):
            feeds[inp.name] = np.full(shape, 0.1, F32)
        elif inp.name in ("uniforms",):
            feeds[inp.name] = np.full(shape, 0.5, F32)
        else:
            feeds[inp.name] = np.zeros(shape, F32)
    return feeds


def make_session(path: str | Path, config: SessionConfig = SessionConfig()) -> SessionInfo:
    """An onnxruntime session on the best provider that really runs, warmed up once.

    Raises ``FileNotFoundError`` for a missing file and :class:`ModelMismatch` for a file that is
    not a usable model (the runtime turns both into a clear refusal).
    """
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model not found: {path}")
    available = set(ort.get_available_providers())
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = config.intra_op_threads
    opts.inter_op_num_threads = config.inter_op_threads
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if config.allow_spinning else "0")
    # Flush subnormal intermediates too (export already zeroes subnormal weights).
    opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    opts.log_severity_level = 3
    tried = []
    for provider in [p for p in config.providers if p in available] or ["CPUExecutionProvider"]:
        tried.append(provider)
        providers: list = [provider]
        if provider == "TensorrtExecutionProvider":
            cache = config.trt_engine_cache_dir or str(path.with_suffix(".trt_cache"))
            Path(cache).mkdir(parents=True, exist_ok=True)
            # The robot has no onnx package: read the input shapes through an unoptimised CPU session.
            probe = ort.SessionOptions()
            probe.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
            inputs = ort.InferenceSession(str(path), sess_options=probe, providers=["CPUExecutionProvider"]).get_inputs()
            trt = {"trt_fp16_enable": config.trt_fp16, "trt_engine_cache_enable": True, "trt_engine_cache_path": cache, "trt_max_workspace_size": config.trt_max_workspace_bytes}
            if _profile(inputs, 1):
                trt.update(trt_profile_min_shapes=_profile(inputs, config.min_k), trt_profile_opt_shapes=_profile(inputs, config.opt_k), trt_profile_max_shapes=_profile(inputs, config.max_k))
            providers = [(provider, trt)]
        try:
            sess = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
            t0 = time.perf_counter()
            sess.run(None, _dummy_feeds(sess, config.opt_k))
            warm = (time.perf_counter() - t0) * 1000.0
        except Exception as exc:  # a provider that fails at run time is skipped, the next tried
            if provider == "CPUExecutionProvider":
                raise ModelMismatch(f"{path}: onnxruntime cannot run this model ({exc})") from exc
            log.warning("%s failed on %s (%s); trying the next provider", provider, path.name, exc)
            continue
        actual = sess.get_providers()[0]
        props = sess.get_modelmeta().custom_metadata_map
        meta = ModelMetadata.from_props(props, str(path)) if props else None
        return SessionInfo(sess, actual, tuple(tried), config.intra_op_threads, warm, meta, path)
    raise ModelMismatch(f"{path}: no execution provider could run the model (tried {tried})")


#: The sampler graph's interface: input and output names with their shapes ("K" is the sample axis,
#: "T" the unrolled steps, "M" the map size); everything float32.
SAMPLER_INPUTS = {"sdf": (1, "M", "M"), "uniforms": ("T", "K"), "jitter": ("T", "K"), "speed": (1,), "dt": (1,)}
SAMPLER_OUTPUTS = {"steer": ("T", "K"), "poses": (3, "T+1", "K")}


def check_sampler_interface(info: SessionInfo) -> None:
    """Refuse a graph whose inputs or outputs are not what :class:`OnnxSampler` feeds and reads
    (names, float32, ranks, the static sizes), even if its metadata was copied from a good one."""
    meta = info.metadata
    assert meta is not None, f"{info.path}: no metadata"  # load_sampler checks it first
    dims = {"M": meta.map_size, "T": meta.sampler_steps, "T+1": meta.sampler_steps + 1}
    sess = info.session

    def check(kind: str, have, want: dict) -> None:
        got = {a.name: a for a in have}
        if set(got) != set(want):
            raise ModelMismatch(f"{info.path}: {kind} are {sorted(got)}, the sampler needs {sorted(want)}")
        for name, shape in want.items():
            arg = got[name]
            if arg.type != "tensor(float)":
                raise ModelMismatch(f"{info.path}: {kind[:-1]} '{name}' is {arg.type}, the sampler needs tensor(float)")
            if len(arg.shape) != len(shape):
                raise ModelMismatch(f"{info.path}: {kind[:-1]} '{name}' has shape {arg.shape}, the sampler needs {shape}")
            for d, w in zip(arg.shape, shape):
                w = dims.get(w, w) if isinstance(w, str) else w
                if isinstance(w, int) and isinstance(d, int) and d != w:
                    raise ModelMismatch(f"{info.path}: {kind[:-1]} '{name}' has shape {arg.shape}, the sampler needs {shape} with {dims}")
                if isinstance(w, int) and not isinstance(d, int):
                    raise ModelMismatch(f"{info.path}: {kind[:-1]} '{name}' has a dynamic size {d!r} where the sampler needs {w}")

    check("inputs", sess.get_inputs(), SAMPLER_INPUTS)
    check("outputs", sess.get_outputs(), SAMPLER_OUTPUTS)


class OnnxSampler:
    """CFU sampling through the exported, unrolled sampler graph: one session call per cycle."""

    name = "cfu"

    def __init__(self, info: SessionInfo, params: BicycleParams, jitter_std_rad: float = math.radians(0.25)):
        if info.metadata is None or info.metadata.graph != "sampler":
            raise ModelMismatch(f"{info.path}: not a sampler graph (export it with export-model)")
        self.info = info
        self.meta = info.metadata
        self.params = params
        self.jitter_std_rad = jitter_std_rad
        self.meta.check(str(info.path), max_steer_rad=params.max_steer_rad, wheelbase_m=params.wheelbase_m)
        check_sampler_interface(info)

    def feeds(self, request: SampleRequest, k: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The request checked and the graph's inputs drawn: ``uniforms``, then ``jitter``, both
        ``(T, K)`` (one method, so that :class:`TableSampler` draws the same samples)."""
        if self.meta.sampler_steps and request.steps != self.meta.sampler_steps:
            raise ModelMismatch(f"{self.info.path}: metadata field 'sampler_steps' is {self.meta.sampler_steps}, the request needs {request.steps}")
        if request.local_map is None:
            raise ValueError("the CFU sampler needs a local map")
        t = request.steps
        return {
            "sdf": np.ascontiguousarray(request.local_map.sdf, dtype=F32)[None],
            "uniforms": rng.random((t, k), dtype=F32),
            "jitter": standard_normal(rng, (t, k)) * F32(self.jitter_std_rad),
            "speed": np.array([request.speed_mps], F32),
            "dt": np.array([request.dt_s], F32),
        }

    def sample(self, request: SampleRequest, k: int, rng: np.random.Generator) -> Rollouts:
        steer, poses = self.info.run(self.feeds(request, k, rng))
        return Rollouts.from_graph(steer, poses, request.speed_mps)


#: The field table graph (:class:`TableSampler`): one file for every horizon.
TABLE_FILE = "table.onnx"
#: The field cells graph (:class:`TableSampler` computing the table rows it visits): one file for every horizon.
CELLS_FILE = "cells.onnx"


class TableSampler(OnnxSampler):
    """CFU sampling as :class:`OnnxSampler` does (the same feeds, drawn by its :meth:`feeds`, and
    the same outputs), with onnxruntime running only the U-Net and the field table (``table.onnx``)
    and the compiled kernel (:class:`cfu.kernels.sampling.FieldTableKernel`) the K x T loop: the
    per-step graph nodes were most of the unrolled graph's time on a CPU. On the cells graph
    (``cells.onnx``: the U-Net's features of the field's cells, the table layer in its metadata)
    the kernel also computes the table rows it visits (a few thousand of the 76k), which saves
    onnxruntime's Gemm over all of them.

    ``steps`` is the horizon it serves (the kernel runs any; the request must ask for this one,
    as :class:`OnnxSampler`'s; 0: any, as the evaluation's sweeps use it): ``meta`` is the table
    graph's metadata with ``sampler_steps`` set to it. Compiles the kernel at construction
    (start-up, never in a cycle)."""

    name = "cfu"

    def __init__(self, info: SessionInfo, params: BicycleParams, steps: int, jitter_std_rad: float = math.radians(0.25)):
        # Not OnnxSampler.__init__: its checks are the unrolled graph's interface.
        from .modelconfig import ModelConfig, field_constants

        meta = info.metadata
        if meta is None or meta.graph not in ("table", "cells"):
            raise ModelMismatch(f"{info.path}: not a field table graph (export it with export-model --graphs table or cells)")
        if not jit.enabled():
            raise ModelMismatch(f"{info.path}: the field table sampler needs the compiled path ({jit.describe()}); load the unrolled sampler graph")
        meta.check(str(info.path), max_steer_rad=params.max_steer_rad, wheelbase_m=params.wheelbase_m)
        cells = meta.graph == "cells"
        try:
            decoder = json.loads(meta.decoder)
            weight, bias = np.asarray(decoder["weight"], F32), np.asarray(decoder["bias"], F32)
            layer = (np.asarray(decoder["table_weight"], F32), np.asarray(decoder["table_bias"], F32)) if cells else None
            config = ModelConfig.from_dict(json.loads(meta.model_config))
        except (ValueError, KeyError, TypeError) as exc:
            raise ModelMismatch(f"{info.path}: metadata field 'decoder' or 'model_config' is malformed ({exc})") from exc
        _, nr, _, nc = config.field_crop
        n_rows = nr * nc * config.field_headings
        outputs = info.session.get_outputs()
        name, want = ("cells", [nr * nc, config.feature_channels]) if cells else ("table", [n_rows, config.field_rank])
        if [o.name for o in outputs] != [name] or list(outputs[0].shape) != want or [i.name for i in info.session.get_inputs()] != ["sdf"]:
            raise ModelMismatch(f"{info.path}: the {name} graph must map 'sdf' to one output '{name}' of shape {want}, "
                                f"it has {[(o.name, o.shape) for o in outputs]}")
        try:
            self.kernel = FieldTableKernel(weight, bias, field_constants(config), n_rows, np.asarray(meta.action_bins_rad, F32),
                                           params.max_steer_rad, params.wheelbase_m, layer)
        except ValueError as exc:
            raise ModelMismatch(f"{info.path}: {exc}") from exc
        self.info = info
        self.meta = replace(meta, sampler_steps=int(steps))
        self.params = params
        self.jitter_std_rad = jitter_std_rad
        warm_up()

    def sample(self, request: SampleRequest, k: int, rng: np.random.Generator) -> Rollouts:
        feeds = self.feeds(request, k, rng)
        source = self.info.run({"sdf": feeds["sdf"]})[0]  # the table, or the cells
        rollouts, steer_rows, pose_rows = Rollouts.step_major(k, request.steps, request.speed_mps)
        self.kernel.sample(source, feeds["uniforms"], feeds["jitter"], request.speed_mps, request.dt_s, out=(steer_rows, pose_rows))
        return rollouts


def compiled_sampler_graph(folder: str | Path) -> Path | None:
    """The graph :class:`TableSampler` samples from in ``folder`` where the compiled path runs:
    :data:`CELLS_FILE`, else :data:`TABLE_FILE`; None without either or without the compiled path."""
    if not jit.enabled():
        return None
    return next((Path(folder) / f for f in (CELLS_FILE, TABLE_FILE) if (Path(folder) / f).is_file()), None)


def sampler_file_name(steps: int) -> str:
    """The one naming rule of the unrolled sampler graphs: ``sampler_T<steps>.onnx`` (one graph per
    horizon in steps; :func:`load_sampler` finds the shipped ones by it, ``scripts/ship_model.py``
    writes them by it)."""
    return f"sampler_T{int(steps)}.onnx"


def shipped_sampler_steps(model_dir: str | Path | None = None) -> list[int]:
    """The horizons (in steps) with a sampler graph in ``model_dir`` (default: the shipped model)."""
    folder = Path(model_dir) if model_dir is not None else default_model_dir()
    found = []
    for f in folder.glob("sampler_T*.onnx"):
        digits = f.stem.removeprefix("sampler_T")
        if digits.isdigit() and f.name == sampler_file_name(int(digits)):
            found.append(int(digits))
    return sorted(found)


def load_sampler(steps: int, params: BicycleParams, config: SessionConfig = SessionConfig(), path: str | Path | None = None,
                 model_dir: str | Path | None = None, map_size: int | None = None, map_resolution_m: float | None = None) -> OnnxSampler:
    """The CFU sampler for a horizon of ``steps``: the graph at ``path``, else the one of
    ``model_dir`` (default: the shipped model) named by :func:`sampler_file_name`; an onnxruntime
    session (:func:`make_session`), its metadata checked against the horizon, the vehicle and, when
    given, the local map; wrapped in :class:`OnnxSampler` (which checks the graph's interface).

    Where the compiled path runs (:func:`cfu.jit.enabled`) and the folder also has the field cells
    graph (:data:`CELLS_FILE`) or else the field table graph (:data:`TABLE_FILE`), a
    :class:`TableSampler` on it instead, checked the same way; the unrolled graph stays the
    fallback (no numba; and the TensorRT path) and must be there either way. A ``path`` to a
    table or cells graph gives a :class:`TableSampler`.

    Raises FileNotFoundError (naming the horizons that are there) and :class:`ModelMismatch`."""
    table_path = None
    if path is None:
        folder = Path(model_dir) if model_dir is not None else default_model_dir()
        path = folder / sampler_file_name(steps)
        if not path.is_file():
            have = shipped_sampler_steps(folder)
            listed = ", ".join(f"{sampler_file_name(t)} ({t} steps)" for t in have) or "none"
            raise FileNotFoundError(f"model not found: {path}: no sampler graph for a {steps}-step horizon; {folder} has {listed}. "
                                    f"Set the horizon to one of those, point model.path at a graph, or export one with "
                                    f"`export-model CHECKPOINT --graphs sampler --steps {steps}`")
        table_path = compiled_sampler_graph(folder)
    info = make_session(table_path or path, config)
    meta = info.metadata
    if meta is None:
        raise ModelMismatch(f"{info.path}: no metadata (export it with export-model)")
    table = meta.graph in ("table", "cells")
    expected: dict[str, Any] = {"graph": meta.graph if table else "sampler", "wheelbase_m": params.wheelbase_m, "max_steer_rad": params.max_steer_rad}
    if not table:
        expected["sampler_steps"] = int(steps)
    if map_size is not None:
        expected["map_size"] = int(map_size)
    if map_resolution_m is not None:
        expected["map_resolution_m"] = float(map_resolution_m)
    meta.check(str(info.path), **expected)
    return TableSampler(info, params, steps) if table else OnnxSampler(info, params)


def onnx_field_sampler(info: SessionInfo, params: BicycleParams) -> PolicySampler:
    """CFU sampling from the exported policy field (any horizon): ORT computes the field, numpy samples."""
    meta = info.metadata
    if meta is None or meta.graph != "field":
        raise ModelMismatch(f"{info.path}: not a field graph")

    def field_fn(sdf: np.ndarray) -> np.ndarray:
        return info.run({"sdf": np.ascontiguousarray(sdf, dtype=F32)[None]})[0]

    from .modelconfig import ModelConfig

    policy = FieldPolicy(field_fn, ModelConfig.from_dict(json.loads(meta.model_config)))
    return PolicySampler(policy, np.asarray(meta.action_bins_rad, F32), params, name="cfu")
