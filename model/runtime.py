"""The live pose estimator: rebuilds the model from a checkpoint alone and steps it causally.

Each `step` takes one frame's 256 sampled points (calibrated world) and returns a pose. Only the
newest frame goes through the point encoder: the features of past frames wait in a buffer, so
the history costs nothing. z is the prior's mean (0) unless `z="sample"`.

The history is taken at fixed times back, not frame counts: the config's offsets (0, 5, 10, 15,
20) count frames of the 20 Hz training data (`HISTORY_RATE_HZ`), so they are 0, 0.25, 0.5, 0.75
and 1.0 s (the paper's). Each step's frame has a timestamp (the sensor's, seconds; by default
the step count at 20 Hz), and for each offset the history holds the newest frame at or before
t - offset (`TIME_TOLERANCE` absorbs timestamp jitter), the oldest frame kept while the stream
is younger than that. At 20 Hz that is exactly frames t-5 ... t-20; at 10 or 30 Hz the same
times back, with no special case. Poses come out one per step, at the sensor's rate.

A live step is two graphs at batch 1: the frame encoder, and the pose generator (history fusion,
condition embeddings, MoE decoder, expanders). `backend` says what runs them:

- ``"onnx"``: both are exported once (``torch.onnx``, the TorchScript-based exporter) and run by
  ONNX Runtime on one thread: the fastest on a CPU (per-op cost of a few microseconds, where
  TorchScript's is tens), and it releases the GIL while it runs;
- ``"torchscript"``: both traced into frozen TorchScript graphs;
- ``"eager"``: the PyTorch modules as they are (the reference the others are tested against);
- ``"auto"`` (default): ``"onnx"`` when ``onnxruntime`` and ``onnx`` are installed (they are
  project dependencies), else ``"torchscript"``.

Everything around the graphs (point groupings, history, decoding) is numpy, so the backends are
interchangeable: the tests hold all three to the eager model's poses.
"""

from __future__ import annotations

import copy
import io
import math
import warnings
from collections import deque
from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.config import MovinConfig
from model.cvae import MovinCVAE
from model.features import CONTACTS, Normaliser, PoseDecoder, pose_features
from model.pointops import precompute_groups
from model.pose import PoseFrame
from model.skeleton import Skeleton, bandai_skeleton, bandai_tpose_rotations
from model.viewframe import turn, turn_g

SHIPPED = Path(__file__).parent / "weights" / "movin.pt"
BACKENDS = ("auto", "onnx", "torchscript", "eager")
ENCODE_INPUTS = ("points", "c1", "g1", "c2", "g2")
GENERATE_INPUTS = ("feats", "offsets", "present", "x_prev", "g_prev", "z")


HISTORY_RATE_HZ = 20.0  # the rate MovinConfig.history's frame offsets count at (the training data's)
# A frame up to this long after a history target time still counts as at it: a sensor's clock
# jitters by a millisecond or so, and a 20 Hz frame stamped 0.2497 s back is the one 0.25 s back.
TIME_TOLERANCE = 2e-3  # s


class CheckpointError(ValueError):
    pass


def load_checkpoint(path: str | Path | None = None) -> dict:
    path = Path(path) if path is not None else SHIPPED
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist (train one with `movin train`)")
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or ck.get("format") != "movin-checkpoint/1":
        found = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
        raise CheckpointError(f"{path} is not a MOVIN checkpoint (format {found!r})")
    for key in ("config", "state_dict", "normaliser"):
        if key not in ck:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    return ck


class _Generate(nn.Module):
    """History features, previous pose and z -> normalised x̂, ĝ (the generator half of a step)."""

    def __init__(self, model: MovinCVAE):
        super().__init__()
        self.model = model

    def forward(self, feats, offsets, present, x_prev, g_prev, z):
        f_p = self.model.embed_points(feats, offsets, present)
        f_x, f_g = self.model.embed_condition(x_prev, g_prev)
        return self.model.generate(z, f_p, f_x, f_g)


def _trace(module: nn.Module, example: tuple) -> torch.jit.ScriptModule:
    """A frozen TorchScript trace of `module` at these example inputs.

    torch 2.13 marks `torch.jit.trace` deprecated in favour of `torch.compile` / `torch.export`,
    but neither suits this CPU live path (compile needs a C++ toolchain and seconds of warm-up;
    an exported program still runs op by op in Python), so the pinned torch's TorchScript is used
    and its deprecation notice silenced here.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # batch-1 branches are meant to be fixed
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(module.eval(), example, check_trace=False)
        return torch.jit.freeze(traced)


def _examples(model: MovinCVAE, norm: Normaliser) -> tuple[tuple, tuple]:
    """Batch-1 example inputs of the encoder and of the generator (whose feature width P is the
    encoder's output, found by running it once)."""
    cfg = model.cfg
    (s1, _, k1), (s2, _, k2) = cfg.sa1, cfg.sa2
    H = len(cfg.history)
    enc = (torch.zeros(1, cfg.n_points, 3), torch.zeros(1, s1, dtype=torch.long),
           torch.zeros(1, s1, k1, dtype=torch.long), torch.zeros(1, s2, dtype=torch.long),
           torch.zeros(1, s2, k2, dtype=torch.long))
    with torch.inference_mode(False), torch.no_grad():
        P = model.frame_encoder(*enc).shape[-1]
    gen = (torch.zeros(1, H, P), torch.zeros(1, H, 3), torch.ones(1, H),
           torch.zeros((1,) + norm.x_mean.shape), torch.zeros(1, len(norm.g_mean)), torch.zeros(1, cfg.latent))
    return enc, gen


class _TorchGraphs:
    """The two halves of a step as torch modules (eager, or traced with `jit`); numpy in and out."""

    def __init__(self, model: MovinCVAE, norm: Normaliser, *, jit: bool):
        self._encode, self._generate = model.frame_encoder, _Generate(model)
        if jit:
            enc, gen = _examples(model, norm)
            with torch.inference_mode(False), torch.no_grad():
                self._encode, self._generate = _trace(self._encode, enc), _trace(self._generate, gen)

    @torch.inference_mode()
    def encode(self, *arrays: np.ndarray) -> np.ndarray:
        return self._encode(*(torch.from_numpy(a) for a in arrays))[0].numpy()

    @torch.inference_mode()
    def generate(self, *arrays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x_hat, g_hat = self._generate(*(torch.from_numpy(a) for a in arrays))
        return x_hat.numpy(), g_hat.numpy()


class _OnnxGraphs:
    """The two halves of a step exported to ONNX and run by ONNX Runtime on `threads` threads."""

    def __init__(self, model: MovinCVAE, norm: Normaliser, *, threads: int):
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = max(1, threads)
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # no busy-wait between frames
        options.log_severity_level = 3
        enc, gen = _examples(model, norm)
        self._encode = ort.InferenceSession(
            _export(model.frame_encoder, enc, ENCODE_INPUTS, ("feat",)), options, providers=["CPUExecutionProvider"])
        self._generate = ort.InferenceSession(
            _export(_Generate(model), gen, GENERATE_INPUTS, ("x_hat", "g_hat")), options,
            providers=["CPUExecutionProvider"])

        # The exporter drops inputs a variant never reads (the previous pose without
        # autoregression): each graph is fed only the inputs it declares, found once here.
        self._encode_feed = _declared(self._encode, ENCODE_INPUTS)
        self._generate_feed = _declared(self._generate, GENERATE_INPUTS)

    def encode(self, *arrays: np.ndarray) -> np.ndarray:
        return self._encode.run(None, {k: arrays[i] for i, k in self._encode_feed})[0][0]

    def generate(self, *arrays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x_hat, g_hat = self._generate.run(None, {k: arrays[i] for i, k in self._generate_feed})
        return x_hat, g_hat


def _declared(session, names: tuple[str, ...]) -> tuple[tuple[int, str], ...]:
    """(position, name) of the inputs among ``names`` that an ONNX Runtime session declares."""
    declared = {i.name for i in session.get_inputs()}
    return tuple((i, k) for i, k in enumerate(names) if k in declared)


def _export(module: nn.Module, example: tuple, inputs: tuple[str, ...], outputs: tuple[str, ...]) -> bytes:
    """`module` at batch 1 as an ONNX model (bytes), by the TorchScript-based exporter."""
    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the tracer's notes on batch-1 branches, the exporter's deprecation
        torch.onnx.export(module.eval(), example, buffer, input_names=list(inputs), output_names=list(outputs),
                          dynamo=False, opset_version=17)
    return buffer.getvalue()


def _resolve_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend != "auto":
        return backend
    try:
        import onnx  # noqa: F401 - the exporter needs it
        import onnxruntime  # noqa: F401
    except ImportError:
        return "torchscript"
    return "onnx"


class PoseEstimator:
    def __init__(
        self,
        model: MovinCVAE,
        norm: Normaliser,
        *,
        z: str = "mean",
        seed: int = 0,
        threads: int | None = 1,
        backend: str = "auto",
        previous: str = "own",
    ):
        if z not in ("mean", "sample"):
            raise ValueError(f"z must be 'mean' or 'sample', got {z!r}")
        if previous not in ("own", "zero"):
            raise ValueError(f"previous must be 'own' or 'zero', got {previous!r}")
        # "zero": every frame conditioned on the mean pose instead of the last prediction, a
        # diagnostic (does the network read the points, or coast on its previous output?)
        self._zero_previous = previous == "zero"
        if threads:
            torch.set_num_threads(threads)
        self.model = model.eval()
        self.cfg: MovinConfig = model.cfg
        self.norm = norm
        self.z_mode = z
        self._seed = seed
        self.generator = torch.Generator().manual_seed(seed)
        self.skeleton: Skeleton = bandai_skeleton()
        self.tpose = bandai_tpose_rotations()
        self._decode = PoseDecoder(self.skeleton)
        self._history_seconds = tuple(k / HISTORY_RATE_HZ for k in self.cfg.history)
        self._z_mean = np.zeros((1, self.cfg.latent), np.float32)  # the prior's mean; read only by the graphs
        self._gm, self._gs = np.asarray(norm.g_mean), np.asarray(norm.g_std)
        self._xm, self._xs = np.asarray(norm.x_mean), np.asarray(norm.x_std)
        self._view = bool(self.cfg.view_frame)
        self._logits = bool(self.cfg.contact_logits)
        self.backend = _resolve_backend(backend)
        if self.backend == "onnx":
            self._graphs = _OnnxGraphs(self.model, norm, threads=threads or 1)
        else:
            self._graphs = _TorchGraphs(self.model, norm, jit=self.backend == "torchscript")
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, **kwargs) -> PoseEstimator:
        ck = load_checkpoint(path)
        model = MovinCVAE(MovinConfig.from_dict(ck["config"]))
        model.load_state_dict(ck["state_dict"])
        return cls(model, Normaliser.from_state(ck["normaliser"]), **kwargs)

    def fork(self) -> PoseEstimator:
        """Another person's estimator: the same network, graphs and statistics, its own history,
        previous pose and generator (seeded as this one was)."""
        other = copy.copy(self)
        other.generator = torch.Generator().manual_seed(self._seed)
        other.reset()
        return other

    @property
    def history_seconds(self) -> tuple[float, ...]:
        """How far back each history frame is taken, seconds (0, 0.25, ..., 1.0 for the paper's)."""
        return self._history_seconds

    def reset(self) -> None:
        # (timestamp, feature, centroid (x, y, z), present) of the frames the history may still need
        self._feats: deque[tuple[float, np.ndarray, tuple, bool]] = deque()
        self._steps = 0
        self.history_times: tuple[float, ...] = ()
        self._g_prev = np.zeros((1, len(self.norm.g_mean)), np.float32)  # normalised: zeros are the mean pose
        self._x_prev = np.zeros((1,) + self.norm.x_mean.shape, np.float32)
        self._centroid = None
        self._yaw_prev = None  # the view frame's yaw of the previous pose (None: no previous pose)

    def history_frames(self, t: float) -> list[int]:
        """Indices into the buffer of the history frames for a frame at time t (see the module
        docstring); the buffer's newest entry is the frame at t."""
        times = [f[0] for f in self._feats]
        out = []
        for back in self._history_seconds:
            target = t - back + TIME_TOLERANCE
            i = len(times) - 1
            while i > 0 and times[i] > target:
                i -= 1
            out.append(i)
        return out

    def _push(self, t: float, entry: tuple) -> None:
        """Append a frame; forget frames older than the newest one at or before the oldest target."""
        if self._feats and t <= self._feats[-1][0]:
            self._feats.clear()  # time went back (a replay that loops): the history starts over
        self._feats.append((t, *entry))
        oldest = t - max(self._history_seconds) + TIME_TOLERANCE
        while len(self._feats) > 1 and self._feats[1][0] <= oldest:
            self._feats.popleft()

    def step(self, sampled: np.ndarray, valid: np.ndarray, timestamp: float | None = None) -> PoseFrame:
        """sampled (N, 3) world, valid (N,), timestamp (s; None: step count / 20 Hz) -> PoseFrame."""
        sampled = np.asarray(sampled, dtype=np.float32)
        valid = np.asarray(valid, dtype=bool)
        if sampled.shape != (self.cfg.n_points, 3) or valid.shape != (self.cfg.n_points,):
            raise ValueError(f"step: need sampled ({self.cfg.n_points}, 3) and valid ({self.cfg.n_points},), "
                             f"got {sampled.shape} and {valid.shape}")
        present = bool(valid.any())
        if present:
            c = sampled[valid].mean(0).astype(np.float64)
            c[1] = 0.0
            self._centroid = c
        elif self._centroid is None:
            self._centroid = np.zeros(3)
        centroid = self._centroid
        centred = np.where(valid[:, None], sampled - centroid.astype(np.float32), 0.0).astype(np.float32, copy=False)
        yaw = math.atan2(centroid[0], centroid[2]) if self._view else 0.0
        if self._view:  # the cloud in its view frame (model.viewframe): distances, hence groupings, unchanged
            centred = turn(centred, -yaw)
        groups = precompute_groups(centred, valid, sa1=self.cfg.sa1, sa2=self.cfg.sa2)
        feat = self._graphs.encode(centred[None], *(groups[k][None] for k in ("c1", "g1", "c2", "g2")))
        t = self._steps / HISTORY_RATE_HZ if timestamp is None else float(timestamp)
        if not math.isfinite(t):
            raise ValueError(f"step: timestamp must be a finite number of seconds, got {timestamp!r}")
        self._steps += 1
        cx, cy, cz = centroid.tolist()
        self._push(t, (feat, (cx, cy, cz), present))
        hist = [self._feats[i] for i in self.history_frames(t)]
        self.history_times = tuple(h[0] for h in hist)  # when each history frame was (s), for checks
        feats = np.stack([h[1] for h in hist])[None]  # (1, H, P)
        # (1, H, 3): each history frame's centroid from this one's, in float64 and then rounded
        offsets = np.array([[(hx - cx, hy - cy, hz - cz) for _, _, (hx, hy, hz), _ in hist]], np.float32)
        if self._view:
            offsets = turn(offsets, -yaw)
            if self._yaw_prev is not None and self._yaw_prev != yaw:  # the previous pose, seen from this view
                g_raw = turn_g(self._g_prev[0].astype(np.float64) * self._gs + self._gm, self._yaw_prev - yaw)
                self._g_prev = ((g_raw - self._gm) / self._gs).astype(np.float32)[None]
        pres = np.array([[float(h[3]) for h in hist]], np.float32)  # (1, H)
        if self.z_mode == "sample":
            z = torch.randn(1, self.cfg.latent, generator=self.generator).numpy()
        else:
            z = self._z_mean
        x_hat, g_hat = self._graphs.generate(feats, offsets, pres, self._x_prev, self._g_prev, z)
        if self._logits:  # contacts come out as logits and go back in as probabilities (mean 0, std 1)
            g_hat = g_hat.copy()
            for i in range(CONTACTS.start, CONTACTS.stop):
                g_hat[0, i] = 1.0 / (1.0 + math.exp(-min(max(float(g_hat[0, i]), -80.0), 80.0)))
        if not self._zero_previous:
            self._x_prev, self._g_prev = x_hat, g_hat
            self._yaw_prev = yaw
        g = g_hat[0] * self._gs + self._gm
        if self._view:
            g = turn_g(g, yaw)  # back to the calibrated world
        x = x_hat[0] * self._xs + self._xm
        return PoseFrame(**self._decode(g, x, centroid))


__all__ = ["PoseEstimator", "PoseFrame", "load_checkpoint", "CheckpointError", "pose_features"]
