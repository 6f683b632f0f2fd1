from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
BARN_DIR = SHARED / "data" / "barn"


@pytest.fixture(scope="session")
def barn_dir() -> Path:
    """The real BARN grids beside the checkout; tests that need them skip when absent."""
    if not (BARN_DIR / "grid_files_derived").is_dir():
        pytest.skip("real BARN data not available (../shared/data/barn)")
    return BARN_DIR
