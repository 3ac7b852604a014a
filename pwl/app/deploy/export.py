"""`python -m pwl.export RUN/policy.pt -o policy.onnx`: a trained policy as one ONNX graph.

The graph is the planning map of the simulator (`PolicyAgent.act`, then the env's clip), written
node by node with onnx's helpers (no tracing):

    obs (N, obs_dim) float32 -> Sub mean -> Div std           the actor's ObsNorm
        -> [Gemm W_i b_i -> Tanh] x layers -> Gemm W b        the 4 x 256 tanh MLP (its mean)
        -> Clip [-max_offset, max_offset] -> offsets (N, H)   the env's clip of the action

and for a candidates head (train.bc.head, agents/candidates.py) the MLP's outputs are the logits of the
lattice's candidates: ArgMax, then that candidate's offsets from the observation's horizon path with the
candidate tables as initializers (`candidate_nodes`; `pwl.head` in the metadata).

with the opset pinned (OPSET) and the weights the numpy actor uses (agents.networks.NumpyMLP: float32,
(in, out) in C order). `metadata_props` carry, as JSON text, the obs spec the policy was trained on
(`pwl.obs_spec`), the observation layout (`pwl.observation_layout`), `pwl.max_offset`, `pwl.algo`,
the source file's SHA-256 (`pwl.policy_sha256`) and `pwl.format`. pwl.ros.policy.OnnxPolicy reads it.

A file that is not a policy.pt (a PPO training checkpoint, anything else), a folder, or an output
that is the input: one line, exit 2, nothing written.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pwl.core.cli import Parser
from pwl.core.outputs import check_distinct, check_output_file, write_outputs
from pwl.ros.policy import FORMAT, INPUT, OUTPUT, PolicyFileError, max_offset_text, observation_layout

OPSET = 17  # ai.onnx opset of the graph (Gemm, Tanh, Clip with min/max inputs: opset 11 and later)
IR_VERSION = 8  # the ONNX IR of opset 17 (onnxruntime 1.10 and later read it)


def _load(policy: Path) -> tuple[Any, dict]:
    """The actor and checkpoint dict of a policy.pt; CheckpointError (one line) for anything else."""
    from agents.policy import CheckpointError, load_policy

    if policy.is_dir():
        raise CheckpointError(f"{policy}: is a folder; give its policy.pt")
    if not policy.is_file():
        raise CheckpointError(f"{policy}: no such file")
    try:
        return load_policy(policy)
    except CheckpointError as e:
        if "not a pwl policy checkpoint" in str(e):
            import torch

            try:
                blob = torch.load(policy, map_location="cpu", weights_only=True)
            except Exception:  # noqa: BLE001
                blob = None
            if isinstance(blob, dict) and str(blob.get("format", "")).startswith("pwl-ppo-train"):
                raise CheckpointError(f"{policy}: a PPO training checkpoint (actor, critic, optimiser), not a "
                                      "policy; export the run's policy.pt") from None
        raise


def build_model(actor, blob: dict) -> "Any":
    """The ONNX ModelProto of an Actor and its checkpoint dict (obs spec, algo)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from agents.networks import NumpyMLP

    spec = dict(blob.get("obs_spec") or {})
    if "max_offset" not in spec or "obs_dim" not in spec:
        raise PolicyFileError("the policy records no obs spec (max_offset, obs_dim): it cannot be exported")
    layout = observation_layout(spec)
    if spec.get("action", "offsets") != "offsets":  # the graph and the car side clip offsets only
        raise PolicyFileError(f"a policy with env.action {spec['action']} (a speed entry): the export writes "
                              "offsets-only policies")
    if "conv" in (blob.get("arch") or {}):
        raise PolicyFileError("a conv1d actor (train.bc.network): the export writes the tanh MLP actor only")
    head = (blob.get("arch") or {}).get("head")
    mlp = NumpyMLP(actor)
    max_offset = float(spec["max_offset"])
    obs_dim, act_dim = int(actor.obs_dim), int(actor.act_dim)
    init = [numpy_helper.from_array(mlp.mean, "obs_mean"), numpy_helper.from_array(mlp.std, "obs_std"),
            numpy_helper.from_array(np.array(-max_offset, np.float32), "clip_lo"),
            numpy_helper.from_array(np.array(max_offset, np.float32), "clip_hi")]
    nodes = [helper.make_node("Sub", [INPUT, "obs_mean"], ["centred"], name="obs_norm_sub"),
             helper.make_node("Div", ["centred", "obs_std"], ["h_in"], name="obs_norm_div")]
    x, last = "h_in", len(mlp.layers) - 1
    for i, (w, b) in enumerate(mlp.layers):
        init += [numpy_helper.from_array(w, f"W{i}"), numpy_helper.from_array(b, f"b{i}")]
        y = f"z{i}" if i < last else "mean"
        nodes.append(helper.make_node("Gemm", [x, f"W{i}", f"b{i}"], [y], name=f"linear{i}"))
        if i < last:
            nodes.append(helper.make_node("Tanh", [y], [f"h{i}"], name=f"tanh{i}"))
            x = f"h{i}"
    if head is None:
        nodes.append(helper.make_node("Clip", ["mean", "clip_lo", "clip_hi"], [OUTPUT], name="clip_offsets"))
    else:  # "mean" holds the candidates' logits: the argmax's offsets from the observation's path
        act_dim = int(spec["horizon"])
        more_init, more_nodes = candidate_nodes(actor, spec, layout, "mean", "clip_lo", "clip_hi")
        init += more_init
        nodes += more_nodes
    graph = helper.make_graph(
        nodes, "pwl_policy",
        [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["batch", obs_dim])],
        [helper.make_tensor_value_info(OUTPUT, TensorProto.FLOAT, ["batch", act_dim])], init)
    import pwl

    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="pwl",
                              producer_version=pwl.__version__, ir_version=IR_VERSION,
                              doc_string="pwl path-planning policy: observation -> lateral offsets of the "
                                         "horizon path (m, left positive), clipped to +-max_offset")
    meta = {"pwl.format": FORMAT, "pwl.obs_spec": json.dumps(spec, sort_keys=True),
            **({"pwl.head": json.dumps(head, sort_keys=True)} if head is not None else {}),
            "pwl.observation_layout": json.dumps(layout), "pwl.max_offset": max_offset_text(max_offset),
            "pwl.algo": str(blob.get("algo", "")), "pwl.input": f"{INPUT}: (batch, {obs_dim}) float32",
            "pwl.output": f"{OUTPUT}: (batch, {act_dim}) float32, metres along the horizon path's left normals"}
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    return model


def candidate_nodes(actor, spec: dict, layout: list, logits: str, lo: str, hi: str) -> tuple[list, list]:
    """Initializers and nodes from the candidates' `logits` (N, C) to the offsets (N, H) (agents/candidates.py):

        k = ArgMax(logits)                                      the candidate (the first of equal logits)
        t = (p1 - p0) / max(|p1 - p0|, 1e-9)                    the path's first two points (car frame)
        e = p0x ty - p0y tx,  slope = Clip(-ty / tx, -1, 1)     pwl.core.planning.start_state
        offsets = Clip(P0[k] + e P1[k] + slope P2[k], lo, hi)   LatticeAgent.candidate_offsets
    """
    from onnx import helper, numpy_helper

    if spec.get("speed") is None:
        raise PolicyFileError("a candidates head with env.speed null: its candidates depend on each path's "
                              "stations, the export writes fixed candidate tables (env.speed set) only")
    lattice = actor.table.lattice
    P0, P1, P2 = lattice._basis(lattice._stations)
    start = next(c["start"] for c in layout if c["name"] == "horizon_path")
    vec = lambda name, values: numpy_helper.from_array(np.array(values, np.int64), name)  # noqa: E731
    init = [numpy_helper.from_array(np.ascontiguousarray(P, np.float32), f"cand_P{i}") for i, P in enumerate((P0, P1, P2))]
    init += [vec("p_axis", [1]), vec("p0x_at", [start]), vec("p0y_at", [start + 1]), vec("p1x_at", [start + 2]),
             vec("p2_end", [start + 4]), vec("c0", [0]), vec("c1", [1]), vec("c2", [2]),
             numpy_helper.from_array(np.array(1e-9, np.float32), "tiny"),
             numpy_helper.from_array(np.array(-1.0, np.float32), "minus_one"),
             numpy_helper.from_array(np.array(1.0, np.float32), "one")]
    n = helper.make_node
    nodes = [n("ArgMax", [logits], ["k"], axis=1, keepdims=0, name="candidate"),
             n("Slice", [INPUT, "p0x_at", "p1x_at", "p_axis"], ["p0"], name="path_p0"),
             n("Slice", [INPUT, "p1x_at", "p2_end", "p_axis"], ["p1"], name="path_p1"),
             n("Sub", ["p1", "p0"], ["d0"]),
             n("Mul", ["d0", "d0"], ["d0sq"]),
             n("ReduceSum", ["d0sq", "p_axis"], ["d0n2"], keepdims=1),
             n("Sqrt", ["d0n2"], ["d0n"]),
             n("Max", ["d0n", "tiny"], ["d0n_safe"]),
             n("Div", ["d0", "d0n_safe"], ["t0"]),
             n("Slice", ["t0", "c0", "c1", "p_axis"], ["tx"]),
             n("Slice", ["t0", "c1", "c2", "p_axis"], ["ty"]),
             n("Slice", ["p0", "c0", "c1", "p_axis"], ["p0x"]),
             n("Slice", ["p0", "c1", "c2", "p_axis"], ["p0y"]),
             n("Mul", ["p0x", "ty"], ["e_a"]),
             n("Mul", ["p0y", "tx"], ["e_b"]),
             n("Sub", ["e_a", "e_b"], ["e"], name="lateral_offset"),
             n("Neg", ["ty"], ["minus_ty"]),
             n("Div", ["minus_ty", "tx"], ["slope_raw"]),
             n("Clip", ["slope_raw", "minus_one", "one"], ["slope"], name="heading_slope"),
             n("Gather", ["cand_P0", "k"], ["P0k"], axis=0),
             n("Gather", ["cand_P1", "k"], ["P1k"], axis=0),
             n("Gather", ["cand_P2", "k"], ["P2k"], axis=0),
             n("Mul", ["e", "P1k"], ["eP1"]),
             n("Add", ["P0k", "eP1"], ["o_a"]),
             n("Mul", ["slope", "P2k"], ["sP2"]),
             n("Add", ["o_a", "sP2"], ["o_b"]),
             n("Clip", ["o_b", lo, hi], [OUTPUT], name="clip_offsets")]
    return init, nodes


def export(policy: str | Path, out: str | Path) -> Path:
    """Write the ONNX export of `policy` (a policy.pt) to `out`; user errors before anything is written."""
    policy, out = Path(policy), Path(out)
    check_output_file(out, "-o")
    check_distinct({"-o": out}, {"the policy": policy})
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise PolicyFileError("pwl.export needs onnx: pip install 'pwl[onnx]'") from None
    actor, blob = _load(policy)
    model = build_model(actor, blob)
    model.metadata_props.add(key="pwl.policy_sha256", value=hashlib.sha256(policy.read_bytes()).hexdigest())
    write_outputs({out: model.SerializeToString()})
    return out


def _row_latency(fn, observations: list, rounds: int) -> tuple[float, float, float]:
    """µs per call of fn(obs): the median wall time over `rounds` passes, the median CPU time of this thread
    over the same passes, and the fastest window of 50 calls (a pass on a machine shared with other jobs
    mostly measures waiting for a core; the CPU time and the best window are what a call costs when it runs)."""
    import statistics
    import time

    for o in observations[:50]:
        fn(o)
    wall, cpu, best = [], [], float("inf")
    for _ in range(rounds):
        t0, c0 = time.perf_counter(), time.thread_time()
        for k in range(0, len(observations), 50):
            w = time.perf_counter()
            chunk = observations[k:k + 50]
            for o in chunk:
                fn(o)
            best = min(best, (time.perf_counter() - w) / len(chunk))
        wall.append((time.perf_counter() - t0) / len(observations))
        cpu.append((time.thread_time() - c0) / len(observations))
    return statistics.median(wall) * 1e6, statistics.median(cpu) * 1e6, best * 1e6


def bench_onnx(rows: int = 2000, rounds: int = 5) -> dict:
    """One-row latency (µs) of an exported default-size actor through onnxruntime (one thread), part of
    `python -m pwl.bench`: `onnx_policy_1row_us` (median wall time; None without onnxruntime), its CPU time
    (`onnx_policy_1row_cpu_us`) and fastest 50-call window (`onnx_policy_1row_best_us`), and the simulator's
    numpy actor on the same observations (`onnx_numpy_policy_1row_us`, `..._cpu_us`). Observations: the
    nudging ones of bench_planners (`[lidar, horizon_path]`, 128 values)."""
    import tempfile

    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return {"onnx_policy_1row_us": None}
    import torch

    from agents.networks import Actor, NumpyMLP
    from pwl.app.bench.bench_planners import record_observations
    from pwl.ros.policy import OnnxPolicy

    observations, spec = record_observations()
    obs = [observations[i % len(observations)] for i in range(rows)]
    torch.manual_seed(0)
    actor = Actor(spec["obs_dim"], spec["horizon"]).eval()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "policy.onnx"
        path.write_bytes(build_model(actor, {"obs_spec": spec, "algo": "bench"}).SerializeToString())
        wall, cpu, best = _row_latency(OnnxPolicy(path), obs, rounds)
    np_wall, np_cpu, _ = _row_latency(NumpyMLP(actor), obs, rounds)
    return {"onnx_policy_1row_us": wall, "onnx_policy_1row_cpu_us": cpu, "onnx_policy_1row_best_us": best,
            "onnx_numpy_policy_1row_us": np_wall, "onnx_numpy_policy_1row_cpu_us": np_cpu}


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m pwl.export", description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="a policy.pt (stage bc or ppo)")
    parser.add_argument("-o", "--out", required=True, help="the ONNX file to write (e.g. policy.onnx)")
    parser.add_argument("--debug", action="store_true", help="a traceback instead of one line on bad input")
    args = parser.parse_args(argv)
    from pwl.app.pipeline.errors import guarded

    def work() -> int:
        out = export(args.policy, args.out)
        print(f"policy -> {out} (opset {OPSET})")
        return 0

    return guarded(work, args.debug, (PolicyFileError, ValueError))  # bad input: one line, exit 2


if __name__ == "__main__":
    sys.exit(main())
