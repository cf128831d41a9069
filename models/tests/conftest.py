import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = ROOT / "sea-tiny"


@pytest.fixture(scope="session")
def small_data(tmp_path_factory) -> Path:
    """A small synthetic dataset (3 train, 2 exo, 2 test images per pair)."""
    from sea import synth

    out = tmp_path_factory.mktemp("synth")
    synth.generate(out, seed=0, train_per_pair=3, exo_per_pair=2, test_per_pair=2)
    return out


@pytest.fixture()
def bundle_copy(tmp_path) -> Path:
    dst = tmp_path / "bundle"
    shutil.copytree(BUNDLE, dst)
    return dst
