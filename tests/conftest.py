import os
from pathlib import Path

# MuJoCo picks its GL backend once, at import: make every in-process renderer headless (EGL)
# before any test imports mujoco (the default, GLFW, aborts the process without a display).
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def _cuda_available() -> bool:
    try:
        import warp as wp
    except ImportError:
        return False
    wp.config.quiet = True
    wp.init()
    return wp.get_cuda_device_count() > 0


@pytest.fixture(params=["cpu", pytest.param("cuda:0", marks=pytest.mark.cuda)])
def device(request):
    """Every Warp device kind: ``cpu``, and ``cuda:0`` (marked ``cuda``; skipped without one)."""
    if request.param != "cpu" and not _cuda_available():
        pytest.skip(f"{request.param} is not available here")
    return request.param


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` beside the repo; tests that need it skip when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    return SHARED_DATA


def pytest_collection_modifyitems(config, items):
    if os.environ.get("VASCSIM_SLOW") == "1" or "slow" in (config.getoption("-m") or ""):
        return
    skip = pytest.mark.skip(reason="slow real-data case; run with VASCSIM_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
