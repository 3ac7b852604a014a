"""Where the repository's shipped assets are (tracks, experiment files)."""
from pathlib import Path

ASSETS = Path(__file__).resolve().parents[2] / "assets"
SKIR = ASSETS / "tracks" / "skir"
SKIR_MAP = SKIR / "skir_map.yaml"
SKIR_RACELINE = SKIR / "skir_raceline.csv"
