"""Where the clinic's server keeps its data by default."""
from pathlib import Path

import platformdirs

DEFAULT_DATA = Path(platformdirs.user_data_dir("vrmi")) / "clinic"
