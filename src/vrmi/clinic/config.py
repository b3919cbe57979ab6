"""Where the clinic's server keeps its data by default, shared by `vrmi serve` and the
commands that open the same data (`vrmi audit`, `vrmi clinician`)."""

from __future__ import annotations

import os
from pathlib import Path

import platformdirs

DATA_ENV = "VRMI_DATA_DIR"
DEFAULT_DATA = Path(platformdirs.user_data_dir("vrmi")) / "clinic"


def data_dir_default() -> Path:
    """$VRMI_DATA_DIR, else the user's data folder's vrmi/clinic."""
    return Path(os.environ.get(DATA_ENV) or DEFAULT_DATA)
