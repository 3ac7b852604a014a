"""Networks shared by BC and PPO: 4 x 256 tanh MLPs (paper §III-A), observation normalisation.

The BC actor and the PPO actor are the same `Actor`, so a BC checkpoint initialises PPO directly.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from pwl.core.mlp import mlp_forward


def layer_init(layer: nn.Linear, std: float = math.sqrt(2.0), bias: float = 0.0) -> nn.Linear:
    """Orthogonal weights, constant bias (CleanRL's initialisation)."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


class _TanhFunction(torch.autograd.Function):
    """tanh as 2 sigmoid(2x) - 1 in float32 (within 2e-7 of torch.tanh; torch's tanh in other
    dtypes), optionally in place; its backward is tanh's own (1 - y^2) g."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, inplace: bool) -> torch.Tensor:
        if inplace:
            ctx.mark_dirty(x)
        if x.dtype == torch.float32:
            y = (x.mul_(2.0) if inplace else x * 2.0).sigmoid_().mul_(2.0).sub_(1.0)
        else:  # bfloat16 (the autocast update): 2 s - 1 would cancel to bfloat16's absolute grid near 0
            y = x.tanh_() if inplace else torch.tanh(x)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y), None


class Tanh(nn.Tanh):
    """The MLPs' activation: nn.Tanh (no state, as in older checkpoints' module lists) computed in
    float32 through torch's sigmoid, ~2x cheaper than torch's tanh on CPUs without AVX-512 (512 x 256 floats:
    ~250 vs 480-610 us on an EPYC Zen 3); `inplace` overwrites its input (after a Linear, whose
    backward does not read its output), as nn.ReLU(inplace=True) does: one activation tensor less
    per layer. The hidden activations are about a quarter of a PPO update's time (docs/ppo.md)."""

    def __init__(self, inplace: bool = False):
        super().__init__()
        self.inplace = inplace

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _TanhFunction.apply(x, self.inplace)


def mlp(inp: int, out: int, hidden: int = 256, layers: int = 4, out_std: float = 1.0) -> nn.Sequential:
    """`layers` hidden tanh layers of `hidden` units, then a linear output."""
    mods: list[nn.Module] = []
    size = inp
    for _ in range(layers):
        mods += [layer_init(nn.Linear(size, hidden)), Tanh(inplace=True)]
        size = hidden
    mods.append(layer_init(nn.Linear(size, out), std=out_std))
    return nn.Sequential(*mods)


def adam(params, lr: float, eps: float = 1e-8) -> torch.optim.Adam:
    """torch's Adam with its fused CPU kernel: one pass over all tensors per step, ~5x faster than the
    per-tensor loop that is torch's CPU default (the same update, to float32 rounding)."""
    return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)


def normalised_mlp(norm: nn.Module, net: nn.Sequential, obs: torch.Tensor, bf16: bool = False) -> torch.Tensor:
    """net(norm(obs)); with `bf16`, the hidden layers under CPU bfloat16 autocast and the output layer
    in float32 (a mean offset or value keeps its float32 resolution; only the features it reads are
    rounded: PPO's update, agents/ppo_update.py)."""
    x = norm(obs)
    if not bf16:
        return net(x)
    *hidden, head = net
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for layer in hidden:
            x = layer(x)
    return head(x.float())


class ObsNorm(nn.Module):
    """Fixed affine observation normalisation (mean, std) stored with the weights."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def set(self, mean: np.ndarray, std: np.ndarray, min_std: float = 0.05) -> None:
        self.mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        # A floor on std: near-constant inputs (beams that always read max range) must not turn
        # numerical noise into large normalised values.
        self.std.copy_(torch.as_tensor(np.maximum(std, min_std), dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.mean) / self.std


class Actor(nn.Module):
    """Observation -> mean offsets (metres), plus a state-independent log-std for PPO."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layers: int = 4, log_std: float = -1.0,
                 out_std: float = 0.01):
        """`out_std` scales the output layer's initial weights: 0.01 starts PPO near zero offsets
        (CleanRL); BC starts from 1.0, a policy whose offsets are random, as in the paper."""
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden, self.layers = obs_dim, act_dim, hidden, layers
        self.norm = ObsNorm(obs_dim)
        self.net = mlp(obs_dim, act_dim, hidden, layers, out_std=out_std)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std)))

    def forward(self, obs: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        return normalised_mlp(self.norm, self.net, obs, bf16)

    def arch(self) -> dict:
        return {"obs_dim": self.obs_dim, "act_dim": self.act_dim, "hidden": self.hidden, "layers": self.layers}

    @torch.no_grad()
    def action(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action for one observation (the mean offsets; a classifier head: its choice's)."""
        return self(torch.as_tensor(obs).unsqueeze(0))[0].numpy()


class ConvActor(Actor):
    """An Actor whose lidar part goes through a 1-D convolution over the beams first (`train.bc.network:
    {kind: conv1d}`): the ranges (normalised as every input) as `scans` channels of `beams` samples (one
    channel per scan of `lidar_history`, newest first; one for `lidar`), `len(channels)` Conv1d layers
    (kernel `kernel`, stride `stride`, zero padding kernel // 2, tanh), flattened and concatenated with
    the other inputs (in their order, the lidar removed), then the tanh MLP. The same filters at every
    beam: "a cluster of hits beside a wall's end" is one pattern wherever it shows in the scan.
    Torch only: NumpyMLP, PPO and the ONNX export take the plain MLP actor and refuse this one."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layers: int = 4, log_std: float = -1.0,
                 out_std: float = 0.01, conv: dict | None = None):
        nn.Module.__init__(self)
        conv = dict(conv or {})
        self.conv = {"start": int(conv["start"]), "beams": int(conv["beams"]), "scans": int(conv.get("scans", 1)),
                     "channels": [int(c) for c in conv.get("channels", [8, 16])],
                     "kernel": int(conv.get("kernel", 5)), "stride": int(conv.get("stride", 2))}
        c = self.conv
        self.obs_dim, self.act_dim, self.hidden, self.layers = obs_dim, act_dim, hidden, layers
        self._lo, self._hi = c["start"], c["start"] + c["scans"] * c["beams"]
        if not 0 <= self._lo < self._hi <= obs_dim:
            raise ValueError(f"conv: the lidar [{self._lo}, {self._hi}) is not inside the {obs_dim} inputs")
        self.norm = ObsNorm(obs_dim)
        mods: list[nn.Module] = []
        size, length = c["scans"], c["beams"]
        for ch in c["channels"]:
            mods += [nn.Conv1d(size, ch, c["kernel"], stride=c["stride"], padding=c["kernel"] // 2), Tanh()]
            size, length = ch, (length + 2 * (c["kernel"] // 2) - c["kernel"]) // c["stride"] + 1
        self.convs = nn.Sequential(*mods)
        self.net = mlp(obs_dim - (self._hi - self._lo) + size * length, act_dim, hidden, layers, out_std=out_std)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std)))

    def forward(self, obs: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        x = self.norm(obs)
        c = self.conv
        scans = x[..., self._lo:self._hi].reshape(*x.shape[:-1], c["scans"], c["beams"])
        lead = scans.shape[:-2]
        feat = self.convs(scans.reshape(-1, c["scans"], c["beams"])).flatten(1).reshape(*lead, -1)
        return self.net(torch.cat([x[..., :self._lo], x[..., self._hi:], feat], dim=-1))

    def arch(self) -> dict:
        return {**super().arch(), "conv": dict(self.conv)}


def conv_spec(obs_spec: dict, channels: list[int], kernel: int, stride: int) -> dict:
    """The ConvActor's `conv` entry for an env's obs spec: where its lidar is (`lidar_history` if present,
    else `lidar`); ValueError if it has none."""
    from agents.lattice import observation_slices

    names = list(obs_spec.get("observation", []))
    key = "lidar_history" if "lidar_history" in names else "lidar" if "lidar" in names else None
    if key is None:
        raise ValueError(f"a conv1d actor needs lidar or lidar_history in env.observation (has {names})")
    sl = observation_slices(obs_spec)[key]
    beams = int(obs_spec["lidar_beams"])
    return {"start": sl.start, "beams": beams, "scans": (sl.stop - sl.start) // beams, "channels": list(channels),
            "kernel": int(kernel), "stride": int(stride)}


class NumpyMLP:
    """A frozen numpy float32 copy of an Actor's mean or a Critic's value (ObsNorm + tanh MLP).

    Planning is one observation per step and a rollout one small batch per step, where torch's
    per-operator dispatch costs more than the arithmetic: this forward pass (the same affine maps
    and tanh, float32) is ~3-8x cheaper per call and agrees with torch to float32 rounding
    (tests/test_bc.py, tests/test_ppo.py). Rebuild it after the weights change."""

    def __init__(self, module: "Actor | Critic"):
        if isinstance(module, ConvActor):
            raise TypeError("a conv1d actor has no numpy forward pass (it runs through torch)")
        linears = [m for m in module.net if isinstance(m, nn.Linear)]
        if len(linears) != module.layers + 1 or not all(isinstance(m, (nn.Linear, nn.Tanh)) for m in module.net):
            raise TypeError(f"{type(self).__name__} expects the tanh MLP of agents.networks.mlp")
        with torch.no_grad():
            self.mean = module.norm.mean.numpy().astype(np.float32)
            self.std = module.norm.std.numpy().astype(np.float32)
            # C order: OpenBLAS multiplies by a transposed (Fortran-order) copy ~3x slower (8 rows: 37 vs 11 us)
            self.layers = [(np.ascontiguousarray(m.weight.numpy().T, dtype=np.float32),
                            m.bias.numpy().astype(np.float32)) for m in linears]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return mlp_forward(obs, self.mean, self.std, self.layers)


class Critic(nn.Module):
    """Observation -> state value; normalises with the actor's statistics."""

    def __init__(self, obs_dim: int, hidden: int = 256, layers: int = 4):
        super().__init__()
        self.layers = layers
        self.norm = ObsNorm(obs_dim)
        self.net = mlp(obs_dim, 1, hidden, layers, out_std=1.0)

    def forward(self, obs: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        return normalised_mlp(self.norm, self.net, obs, bf16).squeeze(-1)
