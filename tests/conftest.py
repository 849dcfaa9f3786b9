"""Shared test helpers: locating the sample volumes that live beside the repository.

The sample data folder (``shared/data``, see its README) is not part of the
repository: a checkout has it at ``<repo>/../shared/data``, and the environment
variable ``CVR_SHARED_DATA`` may point elsewhere.  Tests that need it skip with
a clear reason when it is absent::

    from conftest import shared_data_path

    def test_head(shared_data_dir):
        path = shared_data_path("headsq_ct", "quarter.nhdr")  # skips if missing
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import hypothesis_profiles  # noqa: F401  (registers and loads the Hypothesis profiles)
import pytest

SHARED_DATA_ENV = "CVR_SHARED_DATA"


def shared_data_root() -> Path:
    """Where the sample data folder should be: ``$CVR_SHARED_DATA`` or ``<repo>/../shared/data``."""
    env = os.environ.get(SHARED_DATA_ENV)
    if env:
        return Path(env).expanduser()
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_data_path(*parts: str) -> Path:
    """Path of a file or folder inside the sample data folder, or skip the calling test.

    Call it inside a test or fixture (``pytest.skip`` is raised when the path
    does not exist, with the place looked at and how to point elsewhere).
    """
    root = shared_data_root()
    path = root.joinpath(*parts)
    if not path.exists():
        what = "sample data folder" if not root.is_dir() else "sample file"
        pytest.skip(
            f"{what} not found: {path} (the shared sample data lives beside the repository; "
            f"set {SHARED_DATA_ENV} to its location)"
        )
    return path


@pytest.fixture(scope="session")
def shared_data_dir() -> Path:
    """The sample data folder; the test is skipped when it is absent."""
    return shared_data_path()


def pytest_collection_modifyitems(config, items):
    """Tests marked ``blender`` need the ``bpy`` module: skip them, saying so, without it."""
    if importlib.util.find_spec("bpy") is not None:
        return
    skip = pytest.mark.skip(reason="needs Blender's bpy module (./run test installs it)")
    for item in items:
        if "blender" in item.keywords:
            item.add_marker(skip)
