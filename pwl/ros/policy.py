"""An exported policy (`python -m pwl.export`): one observation (float32) -> H clipped offsets (metres).

The ONNX file holds the whole planning map of the simulator's `PolicyAgent` + env: the observation
normalisation, the tanh MLP, and the clip of the offsets to +-max_offset. Its metadata
(`metadata_props`) carry the obs spec the policy was trained on and the layout of the observation
vector (`pwl.observation_layout`: each component's name, start and size), so a node builds the
same vector the env did.

Two runtimes read the same file:

- `onnxruntime` (default; what a car runs): one thread, ~0.05 ms a row. Agrees with the simulator's
  numpy actor to float32 rounding (~1e-6 m), not bit for bit (other summation orders).
- `numpy`: the graph's initializers evaluated with exactly the arithmetic of the simulator's actor
  (agents.networks.NumpyMLP, then the env's float64 clip; for a candidates head the argmax's candidate as
  LatticeAgent.candidate_offsets computes it): the same offsets bit for bit, so an offline replay
  reproduces a simulated run's commands exactly (needs the `onnx` package to read the file).

The same concept as `agents/policy.py` on the car's side: the exported graph instead of the torch
checkpoint.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from pwl.core.errors import UserError
from pwl.core.mlp import mlp_forward
from pwl.core.obs_layout import ObsSpecError, spec_layout
from pwl.core.planning import candidate_offsets, start_state

FORMAT = "pwl-onnx/1"
INPUT, OUTPUT = "obs", "offsets"
RUNTIMES = ("onnxruntime", "numpy")


class PolicyFileError(UserError):
    """Not a readable policy export, or it does not fit what it is given."""


def observation_layout(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The observation vector's components in order: [{"name", "start", "size"}, ...] (envs/observations.py)."""
    try:
        layout = spec_layout(spec)
    except ObsSpecError as e:
        raise PolicyFileError(str(e)) from None
    total = sum(size for _, _, size in layout)
    if total != int(spec["obs_dim"]):
        raise PolicyFileError(f"the observation components add up to {total} values, the spec says {spec['obs_dim']}")
    return [{"name": name, "start": start, "size": size} for name, start, size in layout]


def _check_file(path: Path) -> None:
    if path.is_dir():
        raise PolicyFileError(f"{path}: is a folder, not an ONNX policy file")
    if not path.is_file():
        raise PolicyFileError(f"{path}: no such file")


class OnnxPolicy:
    """A `pwl.export` ONNX policy: `policy(obs)` -> offsets (H,) float64, clipped to +-max_offset."""

    def __init__(self, path: str | Path, runtime: str = "onnxruntime", threads: int = 1):
        self.path = Path(path)
        if runtime not in RUNTIMES:
            raise PolicyFileError(f"runtime {runtime!r}: allowed {', '.join(RUNTIMES)}")
        _check_file(self.path)
        self.runtime = runtime
        if runtime == "onnxruntime":
            meta = self._open_session(threads)
        else:
            meta = self._open_numpy()
        if meta.get("pwl.format") != FORMAT:
            raise PolicyFileError(f"{self.path}: an ONNX model, but not a pwl policy export ({FORMAT}); "
                                  "write one with python -m pwl.export POLICY.pt -o POLICY.onnx")
        try:
            self.obs_spec = json.loads(meta["pwl.obs_spec"])
            self.layout = json.loads(meta["pwl.observation_layout"])
            self.max_offset = float(meta["pwl.max_offset"])
        except (KeyError, ValueError, TypeError) as e:
            raise PolicyFileError(f"{self.path}: damaged pwl metadata ({e.__class__.__name__}: {e})") from None
        self.metadata = meta
        self.obs_dim = int(self.obs_spec["obs_dim"])
        self.horizon = int(self.obs_spec["horizon"])
        self.head = json.loads(meta["pwl.head"]) if "pwl.head" in meta else None  # a candidates classifier
        if self.head is not None:
            start = next((c["start"] for c in self.layout if c["name"] == "horizon_path"), None)
            if start is None:
                raise PolicyFileError(f"{self.path}: a candidates head without horizon_path in its observation")
            self._path = slice(start, start + 2 * self.horizon)

    # ------------------------------------------------------------------ runtimes

    def _open_session(self, threads: int) -> dict[str, str]:
        try:
            import onnxruntime as ort
        except ImportError:
            raise PolicyFileError("the onnxruntime runtime needs onnxruntime: pip install 'pwl[onnx]'") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001  (onnxruntime raises its own kinds on a bad file)
            raise PolicyFileError(f"{self.path}: not a readable ONNX model ({e.__class__.__name__})") from None
        self._run = self.session.run
        # One row per call through an IO binding on buffers made once (the input's memory is shared with
        # onnxruntime): ~half the per-call overhead of session.run with a feed dict.
        dim, horizon = self.session.get_inputs()[0].shape[1], self.session.get_outputs()[0].shape[1]
        if not (isinstance(dim, int) and isinstance(horizon, int)):
            raise PolicyFileError(f"{self.path}: not a pwl policy export (input/output sizes not fixed)")
        self._feed, self._out = np.zeros((1, dim), np.float32), np.zeros((1, horizon), np.float32)
        self._binding = self.session.io_binding()
        self._binding.bind_ortvalue_input(INPUT, ort.OrtValue.ortvalue_from_numpy(self._feed))
        self._binding.bind_ortvalue_output(OUTPUT, ort.OrtValue.ortvalue_from_numpy(self._out))
        return dict(self.session.get_modelmeta().custom_metadata_map)

    def _open_numpy(self) -> dict[str, str]:
        try:
            import onnx
            from onnx import numpy_helper
        except ImportError:
            raise PolicyFileError("the numpy runtime reads the file with onnx: pip install 'pwl[onnx]'") from None
        try:
            model = onnx.load(str(self.path))
        except Exception as e:  # noqa: BLE001  (protobuf's DecodeError and others)
            raise PolicyFileError(f"{self.path}: not a readable ONNX model ({e.__class__.__name__})") from None
        meta = {p.key: p.value for p in model.metadata_props}
        if meta.get("pwl.format") != FORMAT:
            return meta
        init = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
        try:
            self._mean, self._std = init["obs_mean"], init["obs_std"]
            n = sum(1 for k in init if k.startswith("W"))
            # the layout NumpyMLP keeps: (in, out) float32 in C order
            self._layers = [(np.ascontiguousarray(init[f"W{i}"], np.float32), init[f"b{i}"].astype(np.float32))
                            for i in range(n)]
            self._cand = (init["cand_P0"], init["cand_P1"], init["cand_P2"]) if "pwl.head" in meta else None
        except KeyError as e:
            raise PolicyFileError(f"{self.path}: damaged pwl policy export (no initializer {e})") from None
        return meta

    # ------------------------------------------------------------------ acting

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Offsets (H,) float64 for one observation (obs_dim,)."""
        if self.runtime == "numpy":
            x = mlp_forward(obs, self._mean, self._std, self._layers)  # as the simulator's NumpyMLP
            if self._cand is not None:  # the logits: the argmax's candidate, as LatticeAgent.candidate_offsets
                k = int(np.argmax(x))
                e, slope = start_state(np.asarray(obs, dtype=float)[self._path].reshape(self.horizon, 2))
                P0, P1, P2 = self._cand
                x = candidate_offsets(P0[k], P1[k], P2[k], e, slope, self.max_offset)
            o = x.astype(np.float64)  # PolicyAgent.act, then the env's clip (float64, envs/path_env.py step)
            return np.minimum(np.maximum(o, -self.max_offset), self.max_offset)
        self._feed[0] = obs
        self.session.run_with_iobinding(self._binding)
        return self._out[0].astype(np.float64)

    def batch(self, obs: np.ndarray) -> np.ndarray:
        """Offsets (N, H) float32 for observations (N, obs_dim) in one call (onnxruntime)."""
        if self.runtime == "numpy":
            return np.stack([self(o) for o in obs]).astype(np.float32)
        return self._run(None, {INPUT: np.ascontiguousarray(obs, dtype=np.float32)})[0]

    def __repr__(self) -> str:
        return f"OnnxPolicy({str(self.path)!r}, runtime={self.runtime!r}, obs_dim={self.obs_dim}, " \
               f"horizon={self.horizon}, max_offset={self.max_offset:g})"


def max_offset_text(x: float) -> str:
    """A float as metadata text that reads back as the same float64 (repr round-trips)."""
    if not math.isfinite(x):
        raise ValueError(f"max_offset must be finite, got {x}")
    return repr(float(x))
