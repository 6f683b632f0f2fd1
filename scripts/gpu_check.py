#!/usr/bin/env python3
"""The shipped graphs on an NVIDIA GPU: TensorRT engines (fp32 and fp16) built through
onnxruntime's TensorRT provider and through TensorRT's own builder, their parity with the CPU
provider on the same feeds, and their latency per K next to the CPU provider at one thread.

    scripts/gpu_check.sh [--out DIR]        # the one command: venv, onnxruntime-gpu + tensorrt, then this
    python scripts/gpu_check.py [--out DIR] [--ks 256,1024,2048,4096] [--iters 200] [--cpu-only]

Every graph of the model folder (default: the shipped one) is checked, new ones included. Feeds
are fixed (the project's BARN-style scene for the SDF, seeded uniforms and jitter), so every path
samples the same draws; the reference is the CPU provider on those feeds. ``--cpu-only`` runs the
CPU part alone (the reference, the unoptimised CPU graph as a parity row, CPU latency), which is
what the tests exercise on a machine without a GPU. docs/gpu.md says what is printed and why the
tolerances are what they are.

Exit status: 0 every parity check passed; 1 a parity check or an engine build failed; 2 no GPU
(without ``--cpu-only``) or bad arguments: a message, never a traceback.
"""

from __future__ import annotations

import argparse
import ctypes
import glob
import json
import logging
import math
import os
import platform
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

# TensorRT and cuBLAS use TF32 for fp32 convolutions and GEMMs on Ampere and later unless told not
# to: a 10-bit mantissa would make the "fp32" rows fp16-like. Set before any CUDA library loads.
os.environ.setdefault("NVIDIA_TF32_OVERRIDE", "0")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a file from a checkout: its packages, not an installed copy
    sys.path.insert(0, str(ROOT))

F32 = np.float32
#: The jitter's standard deviation [rad]: OnnxSampler's default, what the robot feeds.
JITTER_STD_RAD = math.radians(0.25)
SPEED_MPS, DT_S = 1.0, 0.1  # the robot's default cycle (config/robot.yaml: 0.1 s steps)
ROBOT_K = 2048  # the robot's budget: the engines' opt shape and the K the parity is judged at


@dataclass(frozen=True)
class Tolerance:
    """What a GPU path must meet against the CPU provider on the same feeds.

    ``rel_max_abs``: max |got - ref| over a plain output, relative to ``max(1, max |ref|)``.
    For a sampler graph: ``min_draw_agreement`` of the T x K steering draws in the same action
    bin; ``min_first_step_agreement`` of the first step's K draws (every sample starts at the
    origin, so these isolate the network and the inverse CDF from diverged states);
    ``max_bin_tv``, the largest total-variation distance between the two paths' per-step
    histograms of action bins (the distribution the controller sees); ``pose_atol_m``, poses of
    the samples whose draws all agree, in metres (headings wrapped).
    """

    rel_max_abs: float
    min_draw_agreement: float
    min_first_step_agreement: float
    max_bin_tv: float
    pose_atol_m: float


#: fp32: the same arithmetic up to summation order and transcendental rounding (TF32 off), so an
#: action flips only where a uniform lies within ~1e-6 of a CDF step or a pose within ~1e-6 cells
#: of a border, and a flipped sample's later draws differ (its states do). fp16: an 11-bit mantissa
#: through the U-Net (~1e-3 per layer, compounding) and in the CDF sums moves boundaries by ~1e-3,
#: positions of up to 60 field cells round to ~0.03 cells, so individual draws flip and a flip
#: diverges its sample; what must hold is the first step and the per-step distribution.
TOLERANCES = {
    "fp32": Tolerance(rel_max_abs=1e-3, min_draw_agreement=0.999, min_first_step_agreement=0.999, max_bin_tv=0.005, pose_atol_m=1e-3),
    "fp16": Tolerance(rel_max_abs=3e-2, min_draw_agreement=0.90, min_first_step_agreement=0.98, max_bin_tv=0.05, pose_atol_m=5e-2),
}


class NoGPU(RuntimeError):
    """No usable NVIDIA GPU: the check stops with a message and exit status 2."""


class Skipped(RuntimeError):
    """A row that cannot run here (a provider or library missing): reported with the reason."""


# ----------------------------------------------------------------------------------------------
# Graphs and feeds
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Graph:
    """One ONNX graph of the model folder: its inputs (``None`` = the dynamic sample axis),
    outputs, and, for a sampler, the action bins its steering is drawn from."""

    path: Path
    kind: str  # the metadata's ``graph`` ("sampler", "field", ...), or the file's stem
    inputs: tuple[tuple[str, tuple[int | None, ...], str], ...]  # (name, shape, onnx type)
    outputs: tuple[str, ...]
    bins_rad: tuple[float, ...] = ()

    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def dynamic(self) -> bool:
        return any(d is None for _, shape, _ in self.inputs for d in shape)

    @property
    def is_sampler(self) -> bool:
        return self.kind == "sampler" and {"steer", "poses"} <= set(self.outputs) and {"uniforms", "jitter"} <= {n for n, _, _ in self.inputs}


def load_graphs(model_dir: Path) -> list[Graph]:
    """Every ``*.onnx`` in ``model_dir``, read through an unoptimised CPU session (no onnx package)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    graphs = []
    for path in sorted(model_dir.glob("*.onnx")):
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        meta = sess.get_modelmeta().custom_metadata_map
        inputs = tuple((i.name, tuple(d if isinstance(d, int) else None for d in i.shape), i.type) for i in sess.get_inputs())
        bins = tuple(float(b) for b in json.loads(meta["action_bins_rad"])) if "action_bins_rad" in meta else ()
        graphs.append(Graph(path, meta.get("graph", path.stem), inputs, tuple(o.name for o in sess.get_outputs()), bins))
    if not graphs:
        raise FileNotFoundError(f"no .onnx graph in {model_dir}")
    return graphs


_SCENE_SDF: dict[tuple[int, int], np.ndarray] = {}


def scene_sdf(shape: tuple[int, int]) -> np.ndarray:
    """The local SDF [m] of one simulated scan in the benchmarks' BARN-style scene (obstacles near
    the robot, as the robot sees them), at the graph's map size; cached."""
    if shape not in _SCENE_SDF:
        from cfu.envs import BarnSettings, generate_barn_env
        from cfu.perception import LidarSpec, LocalMapSpec, local_map_from_scan, simulate_scan

        if shape[0] != shape[1]:
            raise ValueError(f"a local map is square; the graph's sdf is {shape}")
        env = generate_barn_env(np.random.default_rng(0), BarnSettings(0.2, 3))
        scan = simulate_scan(env.grid, np.array([1.5, 0.2, 0.1]), LidarSpec(720, 4.0))
        _SCENE_SDF[shape] = np.ascontiguousarray(local_map_from_scan(scan.ranges_m, scan.angles_rad, LocalMapSpec(size_cells=shape[0])).sdf, F32)
    return _SCENE_SDF[shape]


def build_feeds(graph: Graph, k: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Fixed feeds for ``graph`` at sample count ``k``: the scene's SDF, uniforms in [0, 1),
    jitter ~ N(0, JITTER_STD_RAD) as the robot draws it, the robot's speed and step. The same
    ``(seed, k)`` gives the same arrays, so every provider and precision samples the same draws.
    Another float input gets seeded standard normals, an integer one zeros."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    rng = np.random.default_rng([seed, k])
    feeds = {}
    for name, shape, onnx_type in graph.inputs:
        dims = tuple(k if d is None else d for d in shape)
        if name == "sdf":
            feeds[name] = scene_sdf((dims[-2], dims[-1])).reshape(dims)
        elif name == "uniforms":
            feeds[name] = rng.random(dims, dtype=F32)
        elif name == "jitter":
            feeds[name] = rng.standard_normal(dims, dtype=F32) * F32(JITTER_STD_RAD)
        elif name == "speed":
            feeds[name] = np.full(dims, SPEED_MPS, F32)
        elif name == "dt":
            feeds[name] = np.full(dims, DT_S, F32)
        elif onnx_type == "tensor(float)":
            feeds[name] = rng.standard_normal(dims, dtype=F32)
        elif onnx_type in ("tensor(int64)", "tensor(int32)"):
            feeds[name] = np.zeros(dims, np.int64 if onnx_type.endswith("64)") else np.int32)
        else:
            raise ValueError(f"{graph.path.name}: input '{name}' is {onnx_type}; the check feeds float and integer tensors only")
    return feeds


# ----------------------------------------------------------------------------------------------
# Parity
# ----------------------------------------------------------------------------------------------


def tensor_parity(ref: np.ndarray, got: np.ndarray) -> dict:
    """Max abs error and the scale it is judged against (``max(1, max |ref|)``)."""
    if ref.shape != got.shape:
        raise ValueError(f"shapes differ: {ref.shape} vs {got.shape}")
    err = float(np.abs(ref.astype(np.float64) - got.astype(np.float64)).max()) if ref.size else 0.0
    return {"max_abs_err": err, "scale": max(1.0, float(np.abs(ref).max()) if ref.size else 1.0), "finite": bool(np.isfinite(got).all())}


def steer_bins(steer: np.ndarray, jitter: np.ndarray, bins_rad: np.ndarray) -> np.ndarray:
    """The action bin of each draw ``(T, K)``: the nearest bin to the steering minus its jitter
    (the graph adds the jitter after the draw; a clamp at the steering limit moves a draw by less
    than its jitter, far less than half a bin)."""
    b = np.asarray(bins_rad, np.float64)
    x = steer.astype(np.float64) - jitter.astype(np.float64)
    i = np.clip(np.searchsorted(b, x), 1, len(b) - 1)
    return np.where(np.abs(x - b[i - 1]) <= np.abs(b[i] - x), i - 1, i)


def sampler_parity(ref_steer: np.ndarray, ref_poses: np.ndarray, got_steer: np.ndarray, got_poses: np.ndarray,
                   jitter: np.ndarray, bins_rad: np.ndarray) -> dict:
    """Agreement of two sampler runs on the same feeds: ``steer (T, K)`` [rad], ``poses (3, T + 1, K)``
    (x [m], y [m], heading [rad] wrapped to [-pi, pi)). See :class:`Tolerance` for each figure."""
    if ref_steer.shape != got_steer.shape or ref_poses.shape != got_poses.shape:
        raise ValueError(f"shapes differ: steer {ref_steer.shape} vs {got_steer.shape}, poses {ref_poses.shape} vs {got_poses.shape}")
    a, b = steer_bins(ref_steer, jitter, bins_rad), steer_bins(got_steer, jitter, bins_rad)
    same = a == b
    whole = same.all(axis=0)  # (K,) samples whose every draw agrees
    n_bins = len(bins_rad)
    hist = lambda idx: np.stack([np.bincount(row, minlength=n_bins) for row in idx]) / idx.shape[1]  # noqa: E731
    tv = 0.5 * np.abs(hist(a) - hist(b)).sum(axis=1)
    out = {"draw_agreement": float(same.mean()), "first_step_agreement": float(same[0].mean()), "sample_agreement": float(whole.mean()),
           "max_bin_tv": float(tv.max()), "finite": bool(np.isfinite(got_steer).all() and np.isfinite(got_poses).all()),
           "steer_max_abs_err_rad": None, "pose_max_abs_err_m": None, "heading_max_abs_err_rad": None}
    if same.any():
        out["steer_max_abs_err_rad"] = float(np.abs(ref_steer - got_steer)[same].max())
    if whole.any():
        d = ref_poses[:, :, whole].astype(np.float64) - got_poses[:, :, whole].astype(np.float64)
        out["pose_max_abs_err_m"] = float(np.abs(d[:2]).max())
        out["heading_max_abs_err_rad"] = float(np.abs((d[2] + np.pi) % (2 * np.pi) - np.pi).max())
    return out


def judge(metrics: dict, tol: Tolerance) -> list[str]:
    """What in ``metrics`` (per output: :func:`tensor_parity` or :func:`sampler_parity`) breaks ``tol``."""
    bad = []
    for output, m in metrics.items():
        if not m.get("finite", True):
            bad.append(f"{output}: non-finite values")
        if "max_abs_err" in m and m["max_abs_err"] > tol.rel_max_abs * m["scale"]:
            bad.append(f"{output}: max abs err {m['max_abs_err']:.3g} > {tol.rel_max_abs:g} x {m['scale']:.3g}")
        if "draw_agreement" in m:
            for key, limit in (("draw_agreement", tol.min_draw_agreement), ("first_step_agreement", tol.min_first_step_agreement)):
                if m[key] < limit:
                    bad.append(f"{output}: {key} {m[key]:.4f} < {limit}")
            if m["max_bin_tv"] > tol.max_bin_tv:
                bad.append(f"{output}: max_bin_tv {m['max_bin_tv']:.4f} > {tol.max_bin_tv}")
            for key in ("pose_max_abs_err_m", "heading_max_abs_err_rad"):
                if m[key] is not None and m[key] > tol.pose_atol_m:
                    bad.append(f"{output}: {key} {m[key]:.3g} > {tol.pose_atol_m}")
    return bad


def compare(graph: Graph, feeds: dict[str, np.ndarray], ref: list[np.ndarray], got: list[np.ndarray]) -> dict:
    """Per-output parity of ``got`` against ``ref`` (the CPU provider's) on ``feeds``."""
    outs = dict(zip(graph.outputs, got))
    refs = dict(zip(graph.outputs, ref))
    if graph.is_sampler and graph.bins_rad:
        m = {"steer+poses": sampler_parity(refs["steer"], refs["poses"], outs["steer"], outs["poses"], feeds["jitter"], np.asarray(graph.bins_rad))}
        m.update({n: tensor_parity(refs[n], outs[n]) for n in graph.outputs if n not in ("steer", "poses")})
        return m
    return {n: tensor_parity(refs[n], outs[n]) for n in graph.outputs}


# ----------------------------------------------------------------------------------------------
# The GPU and its libraries
# ----------------------------------------------------------------------------------------------


def gpu_devices() -> list[str]:
    """Names of the CUDA devices the driver shows this process ([] without a driver or a device,
    also under ``CUDA_VISIBLE_DEVICES=""``)."""
    try:
        cuda = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return []
    count = ctypes.c_int(0)
    if cuda.cuInit(0) != 0 or cuda.cuDeviceGetCount(ctypes.byref(count)) != 0:
        return []
    names = []
    for i in range(count.value):
        dev, buf = ctypes.c_int(0), ctypes.create_string_buffer(256)
        cuda.cuDeviceGet(ctypes.byref(dev), i)
        cuda.cuDeviceGetName(buf, 256, dev)
        names.append(buf.value.decode(errors="replace"))
    return names


def _site_libs(pattern: str) -> list[str]:
    """Shared libraries the NVIDIA pip wheels put under site-packages (``nvidia/*/lib``, ``tensorrt_libs``)."""
    import site

    roots = [*site.getsitepackages(), site.getusersitepackages()]
    return sorted({p for r in roots for p in glob.glob(os.path.join(r, "**", pattern), recursive=True)})


def preload_gpu_libs() -> list[str]:
    """Load CUDA, cuDNN, cuBLAS and TensorRT from the pip wheels into this process, so that
    onnxruntime's TensorRT provider (which asks for ``libnvinfer.so.10`` and friends by name) finds
    them without LD_LIBRARY_PATH. Returns what it loaded; a library missing stays missing (the
    provider's row then says so)."""
    import onnxruntime as ort

    preload = getattr(ort, "preload_dlls", None)
    if preload is not None:
        try:
            preload()
        except Exception:  # noqa: BLE001 - best effort: the rows report what is still missing
            pass
    loaded = []
    for pattern in ("libcudart.so.*", "libcublasLt.so.*", "libcublas.so.*", "libcudnn.so.*", "libnvinfer.so.*", "libnvinfer_plugin.so.*", "libnvonnxparser.so.*"):
        for path in _site_libs(pattern):
            try:
                ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
                loaded.append(path)
                break
            except OSError:
                continue
    return loaded


class CudaRuntime:
    """The few CUDA runtime calls the TensorRT builder path needs (no torch, no pycuda): device
    buffers, copies and one stream, through ctypes on the pip wheel's ``libcudart``."""

    H2D, D2H = 1, 2

    def __init__(self) -> None:
        candidates = [*_site_libs("libcudart.so.*"), "libcudart.so"]  # the wheel's (the one onnxruntime loaded) first
        for name in candidates:
            try:
                self.lib = ctypes.CDLL(name)
                break
            except OSError:
                continue
        else:
            raise Skipped("no libcudart (pip install the nvidia-cuda-runtime wheel: onnxruntime-gpu[cuda])")
        self.lib.cudaMalloc.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.c_size_t]
        self.lib.cudaMemcpy.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        self.lib.cudaFree.argtypes = [ctypes.c_void_p]
        self.lib.cudaStreamSynchronize.argtypes = [ctypes.c_void_p]
        self.stream = ctypes.c_void_p()
        self._check(self.lib.cudaStreamCreate(ctypes.byref(self.stream)), "cudaStreamCreate")

    def _check(self, status: int, what: str) -> None:
        if status != 0:
            raise RuntimeError(f"{what} failed with CUDA error {status}")

    def malloc(self, nbytes: int) -> int:
        ptr = ctypes.c_void_p()
        self._check(self.lib.cudaMalloc(ctypes.byref(ptr), max(int(nbytes), 1)), "cudaMalloc")
        return int(ptr.value or 0)

    def to_device(self, ptr: int, host: np.ndarray) -> None:
        self._check(self.lib.cudaMemcpy(ptr, host.ctypes.data, host.nbytes, self.H2D), "cudaMemcpy H2D")

    def to_host(self, host: np.ndarray, ptr: int) -> None:
        self._check(self.lib.cudaMemcpy(host.ctypes.data, ptr, host.nbytes, self.D2H), "cudaMemcpy D2H")

    def sync(self) -> None:
        self._check(self.lib.cudaStreamSynchronize(self.stream), "cudaStreamSynchronize")

    def free(self, ptr: int) -> None:
        self.lib.cudaFree(ptr)


# ----------------------------------------------------------------------------------------------
# Runners: feeds -> outputs, one per path (provider, precision)
# ----------------------------------------------------------------------------------------------

Runner = Callable[[dict[str, np.ndarray]], list[np.ndarray]]


def cpu_runner(graph: Graph, threads: int = 1, optimised: bool = True) -> Runner:
    """The CPU provider: as the robot makes its session (:func:`cfu.inference.make_session`), or,
    ``optimised=False``, the graph as exported (no fusions: a parity row that runs on any CPU)."""
    if optimised:
        from cfu.inference import SessionConfig, make_session

        info = make_session(graph.path, SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=threads, inter_op_threads=1))
        return lambda feeds: info.run(feeds)
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    sess = ort.InferenceSession(str(graph.path), sess_options=opts, providers=["CPUExecutionProvider"])
    return lambda feeds: sess.run(None, feeds)


def ort_trt_runner(graph: Graph, fp16: bool, cache_dir: Path, ks: list[int]) -> Runner:
    """onnxruntime's TensorRT provider through the project's one session factory, with its shape
    profile conventions (min/opt/max K) and an engine cache in ``cache_dir``."""
    import onnxruntime as ort

    from cfu.inference import ModelMismatch, SessionConfig, make_session

    if "TensorrtExecutionProvider" not in ort.get_available_providers():
        raise Skipped(f"onnxruntime {ort.__version__} has no TensorrtExecutionProvider (providers: {ort.get_available_providers()}; pip install onnxruntime-gpu)")
    cfg = SessionConfig(providers=("TensorrtExecutionProvider",), trt_fp16=fp16, trt_engine_cache_dir=str(cache_dir),
                        min_k=min(ks), opt_k=min(max(ks), max(min(ks), ROBOT_K)), max_k=max(ks))
    # make_session logs why a provider failed and then refuses (only this provider was offered):
    # keep that message for the row.
    handler = _Collect()
    warnings = handler.messages
    log = logging.getLogger("cfu.inference")
    log.addHandler(handler)
    try:
        info = make_session(graph.path, cfg)
    except ModelMismatch as exc:
        reason = " ".join(warnings) or str(exc)
        if any(s in reason for s in MISSING_LIBRARY):  # the provider is compiled in, its libraries are not here
            raise Skipped(f"the TensorRT provider cannot load its libraries: {reason}") from exc
        raise RuntimeError(f"the TensorRT provider failed on {graph.path.name}: {reason}") from exc
    finally:
        log.removeHandler(handler)
    if info.provider != "TensorrtExecutionProvider":
        raise RuntimeError(f"make_session ran {graph.path.name} on {info.provider}, not the TensorRT provider ({' '.join(warnings)})")
    return lambda feeds: info.run(feeds)


class _Collect(logging.Handler):
    """Keeps the messages of the warnings it sees."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


#: What onnxruntime says when the TensorRT provider's shared libraries (libnvinfer, CUDA) are
#: missing: the provider list is fixed at compile time, so only loading it tells.
MISSING_LIBRARY = ("Failed to load", "cannot open shared object", "libnvinfer", "libcudart", "libcudnn", "libcublas")


class TrtEngineRunner:
    """TensorRT's own builder: the ONNX parser's network, one optimisation profile over the K axis
    (min/opt/max as the provider's), FP16 on request and TF32 off, run on the runtime's stream.
    A call copies the feeds in and the outputs out, as a host-side caller pays."""

    def __init__(self, graph: Graph, fp16: bool, ks: list[int], cuda: CudaRuntime, timing_cache: Any = None):
        try:
            import tensorrt as trt
        except ImportError as exc:
            raise Skipped(f"no tensorrt module ({exc}; pip install tensorrt-cu13)") from exc
        self.trt, self.cuda, self.graph = trt, cuda, graph
        logger = trt.Logger(trt.Logger.WARNING)
        builder = trt.Builder(logger)
        network = builder.create_network(0)
        parser = trt.OnnxParser(network, logger)
        if not parser.parse_from_file(str(graph.path)):
            errors = "; ".join(str(parser.get_error(i)) for i in range(parser.num_errors))
            raise RuntimeError(f"TensorRT's ONNX parser refused {graph.path.name}: {errors}")
        config = builder.create_builder_config()
        config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, 1 << 30)
        config.clear_flag(trt.BuilderFlag.TF32)
        if fp16:
            config.set_flag(trt.BuilderFlag.FP16)
        if timing_cache is not None:
            config.set_timing_cache(timing_cache, False)
        if graph.dynamic:
            profile = builder.create_optimization_profile()
            lo, hi = min(ks), max(ks)
            opt = min(hi, max(lo, ROBOT_K))
            for name, shape, _ in graph.inputs:
                if None in shape:
                    lo_s, opt_s, hi_s = (tuple(k if d is None else d for d in shape) for k in (lo, opt, hi))
                    profile.set_shape(name, lo_s, opt_s, hi_s)
            config.add_optimization_profile(profile)
        plan = builder.build_serialized_network(network, config)
        if plan is None:
            raise RuntimeError(f"TensorRT could not build an engine of {graph.path.name} (its log above says why)")
        self.engine = trt.Runtime(logger).deserialize_cuda_engine(plan)
        self.context = self.engine.create_execution_context()
        self.buffers: dict[str, tuple[int, int]] = {}  # name -> (device pointer, bytes)

    def _buffer(self, name: str, nbytes: int) -> int:
        ptr, size = self.buffers.get(name, (0, 0))
        if size < nbytes:
            if ptr:
                self.cuda.free(ptr)
            ptr, size = self.cuda.malloc(nbytes), nbytes
            self.buffers[name] = (ptr, size)
        return ptr

    def __call__(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        trt, ctx = self.trt, self.context
        for name, _, _ in self.graph.inputs:
            host = np.ascontiguousarray(feeds[name])
            ptr = self._buffer(name, host.nbytes)
            self.cuda.to_device(ptr, host)
            ctx.set_input_shape(name, host.shape)
            ctx.set_tensor_address(name, ptr)
        outs = []
        for name in self.graph.outputs:
            shape = tuple(ctx.get_tensor_shape(name))
            host = np.empty(shape, trt.nptype(self.engine.get_tensor_dtype(name)))
            ctx.set_tensor_address(name, self._buffer(name, host.nbytes))
            outs.append(host)
        if not ctx.execute_async_v3(self.cuda.stream.value or 0):
            raise RuntimeError(f"TensorRT failed to run {self.graph.path.name}")
        self.cuda.sync()
        for name, host in zip(self.graph.outputs, outs):
            self.cuda.to_host(host, self.buffers[name][0])
        return outs


# ----------------------------------------------------------------------------------------------
# Timing, the rows, the report
# ----------------------------------------------------------------------------------------------


def latency_ms(run: Runner, feeds: dict[str, np.ndarray], iters: int, warmup: int) -> dict:
    """p50 / p99 / max wall time [ms] of ``iters`` calls after ``warmup`` (outputs copied back)."""
    for _ in range(warmup):
        run(feeds)
    ms = np.empty(iters)
    for i in range(iters):
        t0 = time.perf_counter()
        run(feeds)
        ms[i] = (time.perf_counter() - t0) * 1000.0
    return {"p50_ms": round(float(np.percentile(ms, 50)), 4), "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "max_ms": round(float(ms.max()), 4), "n": iters}


@dataclass
class Row:
    """One graph on one path: how long its engine took to build, its parity, its latency per K."""

    graph: str
    path: str  # "cpu-ep", "cpu-ep-unoptimised", "ort-trt-ep", "trt-builder"
    precision: str
    build_s: float | None = None
    parity: dict = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    latency: dict = field(default_factory=dict)  # "K" -> stats ("-" for a graph without a K axis)
    skipped: str = ""
    error: str = ""


def exit_status(rows: list[Row]) -> int:
    """0 when every row that ran passed; 1 when a parity check or a build failed (skips are not failures)."""
    return 1 if any(r.failures or r.error for r in rows) else 0


def check_graph(graph: Graph, args: argparse.Namespace, cache_root: Path, cuda: CudaRuntime | None, deadline: float,
                timing_cache: Any, say: Callable[[str], None]) -> list[Row]:
    """Every path of one graph: the CPU reference first, then each GPU path and precision."""
    ks = args.ks if graph.dynamic else [0]
    parity_k = min(max(args.ks), max(min(args.ks), ROBOT_K)) if graph.dynamic else 0
    pfeeds = build_feeds(graph, max(parity_k, 1))
    cpu = cpu_runner(graph, threads=1)
    ref = cpu(pfeeds)
    rows: list[Row] = []

    def timed(row: Row, run: Runner) -> None:
        for k in ks:
            row.latency[str(k) if k else "-"] = latency_ms(run, build_feeds(graph, max(k, 1)), args.iters, args.warmup)
        say(f"  {graph.name:18s} {row.path:20s} {row.precision}: " + ", ".join(f"K={k} {s['p50_ms']:.3f}/{s['p99_ms']:.3f} ms" for k, s in row.latency.items())
            + (f" (build {row.build_s:.1f} s)" if row.build_s is not None else ""))

    base = Row(graph.name, "cpu-ep", "fp32")
    timed(base, cpu)
    rows.append(base)
    paths: list[tuple[str, str, Callable[[], Runner]]] = [("cpu-ep-unoptimised", "fp32", lambda: cpu_runner(graph, 1, optimised=False))]
    if not args.cpu_only:
        def ort_trt(precision: str) -> Callable[[], Runner]:
            return lambda: ort_trt_runner(graph, precision == "fp16", cache_root / graph.name / precision, args.ks)

        def trt_builder(precision: str) -> Callable[[], Runner]:
            return lambda: _trt_runner(graph, precision == "fp16", args.ks, cuda, timing_cache)

        paths += [("ort-trt-ep", p, ort_trt(p)) for p in ("fp32", "fp16")] + [("trt-builder", p, trt_builder(p)) for p in ("fp32", "fp16")]
    for path, precision, make in paths:
        row = Row(graph.name, path, precision)
        rows.append(row)
        if time.monotonic() > deadline:
            row.skipped = f"time budget ({args.budget_s:.0f} s) spent before this row"
            say(f"  {graph.name:18s} {path:20s} {precision}: skipped ({row.skipped})")
            continue
        try:
            t0 = time.perf_counter()
            run = make()
            row.build_s = round(time.perf_counter() - t0, 2)
            row.parity = compare(graph, pfeeds, ref, run(pfeeds))
            row.parity["k"] = parity_k or None
            row.failures = judge({k: v for k, v in row.parity.items() if k != "k"}, TOLERANCES[precision])
            if path != "cpu-ep-unoptimised" or args.cpu_only:  # on a GPU machine: its parity only, the time goes to the engines
                timed(row, run)
            if row.failures:
                say(f"  {graph.name:18s} {path:20s} {precision}: PARITY FAILED: " + "; ".join(row.failures))
        except Skipped as exc:
            row.skipped = str(exc)
            say(f"  {graph.name:18s} {path:20s} {precision}: skipped ({row.skipped})")
        except Exception as exc:  # noqa: BLE001 - one failed build is a failed row, the others still run
            row.error = f"{type(exc).__name__}: {exc}"
            say(f"  {graph.name:18s} {path:20s} {precision}: FAILED ({row.error})\n" + traceback.format_exc(limit=3))
    return rows


def _trt_runner(graph: Graph, fp16: bool, ks: list[int], cuda: CudaRuntime | None, timing_cache: Any) -> Runner:
    if cuda is None:
        raise Skipped("no CUDA runtime for TensorRT's builder path")
    return TrtEngineRunner(graph, fp16, ks, cuda, timing_cache)


def versions() -> dict:
    """The libraries a row ran on (absent ones as None)."""
    import onnxruntime as ort

    out: dict[str, Any] = {"python": platform.python_version(), "numpy": np.__version__, "onnxruntime": ort.__version__,
                           "onnxruntime_providers": ort.get_available_providers()}
    try:
        import tensorrt

        out["tensorrt"] = tensorrt.__version__
    except ImportError:
        out["tensorrt"] = None
    return out


def markdown(report: dict) -> str:
    """The report as a Markdown page: machine, tolerances, then one table per graph."""
    m = report["machine"]
    lines = ["# GPU check of the shipped graphs", "",
             f"- GPU: {', '.join(report['gpus']) or 'none (CPU only)'}; CPU: {m['cpu']}, {m['cores']} cores, load {m['load_avg']}",
             f"- onnxruntime {report['versions']['onnxruntime']}, TensorRT {report['versions']['tensorrt']}, numpy {report['versions']['numpy']}, Python {report['versions']['python']}",
             f"- {report['iters']} timed runs after {report['warmup']} warm-up per K; parity at K = {report['parity_k']} on fixed feeds against the CPU provider; "
             f"latency = one call with the feeds in host memory and the outputs copied back; {report['elapsed_s']:.0f} s in all", "",
             "| precision | max rel err | min draw agreement | min first-step agreement | max bin TV | pose atol [m] |", "|---|---|---|---|---|---|"]
    for p, t in report["tolerances"].items():
        lines.append(f"| {p} | {t['rel_max_abs']:g} | {t['min_draw_agreement']} | {t['min_first_step_agreement']} | {t['max_bin_tv']} | {t['pose_atol_m']} |")
    by_graph: dict[str, list[dict]] = {}
    for r in report["rows"]:
        by_graph.setdefault(r["graph"], []).append(r)
    for g, rows in by_graph.items():
        ks = list(rows[0]["latency"])
        lines += ["", f"## {g}", "", "| path | precision | build [s] | parity | " + " | ".join(f"K={k} p50 / p99 [ms]" for k in ks) + " |",
                  "|---|---|---|---|" + "---|" * len(ks)]
        for r in rows:
            status = r["skipped"] and f"skipped: {r['skipped']}" or r["error"] and f"FAILED: {r['error']}" or _parity_cell(r)
            cells = [f"{r['latency'][k]['p50_ms']:.3f} / {r['latency'][k]['p99_ms']:.3f}" if k in r["latency"] else "-" for k in ks]
            build = f"{r['build_s']:.1f}" if r["build_s"] is not None else "-"
            lines.append(f"| {r['path']} | {r['precision']} | {build} | {status} | " + " | ".join(cells) + " |")
    lines += ["", f"Result: {'all parity checks passed' if report['exit_status'] == 0 else 'a parity check or a build FAILED'} (exit status {report['exit_status']})."]
    return "\n".join(lines) + "\n"


def _parity_cell(r: dict) -> str:
    if not r["parity"]:
        return "reference"
    parts = []
    for name, m in r["parity"].items():
        if name == "k":
            continue
        if "draw_agreement" in m:
            pose = m["pose_max_abs_err_m"]
            parts.append(f"draws {m['draw_agreement']:.4f}, step 1 {m['first_step_agreement']:.4f}, TV {m['max_bin_tv']:.4f}, pose err "
                         + (f"{pose:.2g} m" if pose is not None else "-"))
        else:
            parts.append(f"{name} err {m['max_abs_err']:.2g}")
    return ("FAIL: " + "; ".join(r["failures"]) + "; " if r["failures"] else "ok: ") + "; ".join(parts)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="gpu_check.py", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Exit status: 0 all parity checks passed, 1 a parity check or a build failed, 2 no GPU or bad arguments.")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "gpu-check", help="folder for gpu_check.json and gpu_check.md (default results/gpu-check)")
    p.add_argument("--model-dir", type=Path, default=None, help="folder of .onnx graphs (default: the shipped model, cfu/models/default)")
    p.add_argument("--ks", default="256,1024,2048,4096", help="sample counts K to time (the engines' profile spans their min to max)")
    p.add_argument("--iters", type=int, default=200, help="timed calls per K and path")
    p.add_argument("--warmup", type=int, default=20, help="untimed calls before them")
    p.add_argument("--budget-s", type=float, default=240.0, help="start no new engine build after this many seconds (rows then say skipped)")
    p.add_argument("--cpu-only", action="store_true", help="the CPU part alone (reference, unoptimised-graph parity, CPU latency): no GPU needed")
    args = p.parse_args(argv)
    try:
        args.ks = sorted({int(k) for k in args.ks.split(",")})
    except ValueError:
        p.error(f"--ks must be comma-separated integers, got {args.ks!r}")
    if not args.ks or args.ks[0] < 1:
        p.error("--ks must be positive")
    if args.iters < 1 or args.warmup < 0:
        p.error("--iters must be >= 1 and --warmup >= 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    started = time.monotonic()

    def say(msg: str) -> None:
        print(msg, flush=True)

    gpus: list[str] = []
    if not args.cpu_only:
        gpus = gpu_devices()
        if not gpus:
            print("gpu_check: no NVIDIA GPU visible to this process (no libcuda.so.1 driver library, no device, or "
                  "CUDA_VISIBLE_DEVICES hides them). Run it on a machine with an NVIDIA GPU and driver, or run "
                  "`python scripts/gpu_check.py --cpu-only` for the CPU part.", file=sys.stderr)
            return 2
    from cfu.inference import default_model_dir
    from cfu.machine import describe

    model_dir = args.model_dir or default_model_dir()
    try:
        graphs = load_graphs(model_dir)
    except (FileNotFoundError, OSError) as exc:
        print(f"gpu_check: {exc}", file=sys.stderr)
        return 2
    cuda = None
    timing_cache = None
    if not args.cpu_only:
        loaded = preload_gpu_libs()
        say(f"GPU: {', '.join(gpus)}; loaded {len(loaded)} CUDA/TensorRT libraries from the pip wheels")
        try:
            cuda = CudaRuntime()
        except Skipped as exc:
            say(f"TensorRT builder rows will be skipped: {exc}")
        try:
            import tensorrt as trt

            timing_cache = trt.Builder(trt.Logger(trt.Logger.WARNING)).create_builder_config().create_timing_cache(b"")
        except Exception:  # noqa: BLE001 - no tensorrt: its rows say so
            timing_cache = None
    machine = describe()
    ver = versions()
    say(f"machine: {machine['cpu']}, {machine['cores']} cores, load {machine['load_avg']}; onnxruntime {ver['onnxruntime']}, "
        f"TensorRT {ver['tensorrt']}; graphs: {', '.join(g.path.name for g in graphs)}")
    say("latency p50/p99 per K (ms), CPU provider at 1 thread first:")
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        deadline = started + args.budget_s
        rows = [r for g in graphs for r in check_graph(g, args, Path(tmp) / "trt-cache", cuda, deadline, timing_cache, say)]
    status = exit_status(rows)
    report = {"gpus": gpus, "machine": machine, "versions": ver, "model_dir": str(model_dir), "ks": args.ks, "iters": args.iters, "warmup": args.warmup,
              "parity_k": min(max(args.ks), max(min(args.ks), ROBOT_K)), "tf32": os.environ.get("NVIDIA_TF32_OVERRIDE") != "0",
              "tolerances": {k: asdict(v) for k, v in TOLERANCES.items()}, "rows": [asdict(r) for r in rows],
              "elapsed_s": round(time.monotonic() - started, 1), "exit_status": status}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gpu_check.json").write_text(json.dumps(report, indent=1))
    md = markdown(report)
    (args.out / "gpu_check.md").write_text(md)
    say("\n" + md)
    say(f"wrote {args.out / 'gpu_check.json'} and {args.out / 'gpu_check.md'}")
    return status


if __name__ == "__main__":
    sys.exit(main())
