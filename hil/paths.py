"""Where the project's own files are: configs, the DBC, the firmware sources."""
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
DBC_FILE = CONFIGS / "hil.dbc"
SCENARIOS = CONFIGS / "scenarios"
FIRMWARE = ROOT / "firmware_ref"
