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


@pytest.fixture(scope="session")
def plane_calibration_half():
    """A calibration estimated by the simulated flow (board images, Gray code, the solve;
    never the rig's truth) on the ideal virtual rig's plane at half resolution (640x360
    camera, 960x540 projector): 8 Gray code poses, 10 camera-only views. Shared by the
    projector-calibration and the accuracy tests (it costs ~25 s); tests that change it
    take a copy. Returns (Calibration, VirtualRig)."""
    from app.calibrate.simulated import simulate_calibration

    return simulate_calibration("plane", poses=8, camera_views=10, seed=0, scale=0.5)


# Fixtures that cost seconds to build (a calibration, a bench over rendered frames, a
# rig's area): the tests that use one run on one xdist worker (``--dist loadgroup`` in
# pyproject.toml), so it is built once, not once per worker. A session fixture shares its
# group across files; a module fixture's group is its file's.
SHARED_ONCE = {"plane_calibration_half": "session",   # ~25-40 s
               "rig_results": "module", "rig_results_full": "module",  # test_refine_rig: 3-37 s
               "wavy": "module",                                       # test_depth_estimate: 5-12 s
               "floor_rig": "module"}                                  # test_area: 3-8 s


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    for item in items:
        for name in getattr(item, "fixturenames", ()):
            scope = SHARED_ONCE.get(name)
            if scope is not None:
                group = name if scope == "session" else item.module.__name__
                item.add_marker(pytest.mark.xdist_group(group))
                break
