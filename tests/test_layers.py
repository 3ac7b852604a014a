"""The layer contract (setup.cfg [importlinter]) holds, and the light modules stay light."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.skipif(shutil.which("lint-imports") is None, reason="import-linter is in the [test] extra")
def test_import_contracts_hold():
    run = subprocess.run(["lint-imports", "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-2000:]


@pytest.mark.parametrize("module", ["controllers.mpc", "pwl", "pwl.core.planning", "pwl.core.track"])
def test_light_imports_load_no_simulator_or_learner(module):
    code = (f"import sys; import {module}; "
            "print(sorted(m for m in ('gymnasium', 'torch', 'pymunk') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_gym_make_after_import_pwl():
    code = ("import gymnasium as gym, pwl; env = gym.make('pwl/PathPlanning-v0'); "
            "obs, _ = env.reset(seed=0); print(obs.shape[0])")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert int(out.stdout.strip()) == 108 + 20 + 2
