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


def test_no_import_circle():
    """No module reaches itself through imports (function-level ones included; TYPE_CHECKING-only ones
    are not imports at run time)."""
    grimp = pytest.importorskip("grimp")  # import-linter's graph builder, in the [test] extra
    graph = grimp.build_graph("pwl", "envs", "agents", "controllers", exclude_type_checking_imports=True)
    circles = []
    for module in sorted(graph.modules):
        for imported in graph.find_modules_directly_imported_by(module):
            if graph.chain_exists(importer=imported, imported=module):
                circles.append(f"{module} -> {imported}")
    assert not circles, circles


def test_the_foundation_imports_nothing_by_name():
    """pwl/core loads no module by a string (the layers above hand it their loaders: registry.add_loader)."""
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "pwl" / "core").rglob("*.py")
                 if "__import__(" in p.read_text() or "import_module(" in p.read_text()]
    assert not offenders, offenders


def test_no_source_file_over_600_lines():
    """A module a reader can hold: the packages' and the tests' files stay under 600 lines."""
    long = {str(p.relative_to(ROOT)): n for pkg in ("pwl", "envs", "agents", "controllers", "tests")
            for p in (ROOT / pkg).rglob("*.py") if (n := len(p.read_text().splitlines())) > 600}
    assert not long, long
