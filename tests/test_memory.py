"""pwl.core.memory: glibc keeps a training step's freed tensors instead of faulting them in again."""
import subprocess
import sys

import pytest

SCRIPT = r"""
import resource, sys, torch
from concurrent.futures import ThreadPoolExecutor
torch.set_num_threads(1)
if sys.argv[1] == "keep":
    from pwl.core.memory import keep_freed_memory
    assert keep_freed_memory()
nets = [torch.nn.Sequential(*[m for _ in range(4) for m in (torch.nn.Linear(256, 256), torch.nn.Tanh())])
        for _ in range(2)]
x = torch.randn(512, 256)
def steps(net, n):
    for _ in range(n):
        net.zero_grad(set_to_none=True)
        net(x).sum().backward()
pool = ThreadPoolExecutor(1)  # two networks in two threads, as PPO's update
def both(n):
    other = pool.submit(steps, nets[1], n)
    steps(nets[0], n)
    other.result()
both(5)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
both(40)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 40)
"""


def _faults_per_step(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def test_kept_memory_cuts_the_page_faults_of_training_steps():
    """Two threads of forward/backward steps on 512 x 256 activations: where glibc gives the freed
    blocks back (>= 50 page faults per step), keep_freed_memory() at least halves the faults."""
    from pwl.core.memory import keep_freed_memory

    if not keep_freed_memory():
        pytest.skip("no glibc mallopt here")
    # the median of 3 runs each: on a loaded machine one run's count can be off by a factor of two
    plain = sorted(_faults_per_step("plain") for _ in range(3))[1]
    kept = sorted(_faults_per_step("keep") for _ in range(3))[1]
    if plain < 50:
        pytest.skip(f"this C library keeps the memory anyway ({plain:.0f} faults per step)")
    assert kept <= 0.5 * plain, (plain, kept)
