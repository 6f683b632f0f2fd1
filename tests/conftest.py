import os
from pathlib import Path

import pytest

# The optional real BARN data (docs/method.md section 9): a folder holding grid_files_derived/.
# By default the one a workspace keeps beside the checkout; CFU_BARN_DATA points elsewhere.
SHARED = Path(__file__).resolve().parents[1].parent / "shared"
BARN_DIR = Path(os.environ.get("CFU_BARN_DATA") or SHARED / "data" / "barn")


@pytest.fixture(scope="session")
def barn_dir() -> Path:
    """The real BARN data (``grid_files_derived/grid_<i>.npy``); tests that need it skip when absent."""
    if not (BARN_DIR / "grid_files_derived").is_dir():
        pytest.skip(
            "the optional BARN data is not available (docs/method.md section 9): set CFU_BARN_DATA "
            "to a folder holding grid_files_derived/grid_<i>.npy"
        )
    return BARN_DIR
