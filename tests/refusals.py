"""Bad-input helpers: an experiment file from sections, and the check that a run of it is refused."""
from __future__ import annotations

from pathlib import Path

import yaml

from pwl.app.pipeline.run import main

ROOT = Path(__file__).resolve().parent.parent
SKIR = ROOT / "assets" / "tracks" / "skir"
QUICK = {"eval": {"episodes": 1, "video": False, "progress_bar": False}, "env": {"time_limit_s": 0.5}}


def experiment(tmp_path: Path, **sections) -> Path:
    data = {"name": "bad", "output": str(tmp_path / "out"),
            "track": {"map": str(SKIR / "skir_map.yaml"), "raceline": str(SKIR / "skir_raceline.csv")}}
    for key, value in {**QUICK, **sections}.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        elif isinstance(value, dict) and key in QUICK:
            data[key] = {**QUICK[key], **value}
        else:
            data[key] = value
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def assert_refused(capsys, path: Path, *overrides: str, out: Path | None = None, expect: str = "") -> str:
    code = main([str(path), *[a for o in overrides for a in ("--set", o)]])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and 1 <= len(err.strip().splitlines()) <= 3, err
    assert expect in err, err
    if out is None:
        out = path.parent / "out"
    assert not out.exists(), sorted(out.rglob("*"))
    return err

