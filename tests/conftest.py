import os
from pathlib import Path

# widget tests run without a display
os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def shared_data():
    """The real public data in ../shared/data; tests skip with a reason where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("shared data not found at ../shared/data (relative to the repository)")
    return SHARED_DATA
