import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = ROOT / "sea-tiny"
REPO = ROOT.parent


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


@pytest.fixture(scope="session")
def sea_serve_binary() -> Path:
    """The debug sea-serve binary, built (or confirmed current) by cargo first."""
    subprocess.run(["cargo", "build", "--bin", "sea-serve"], cwd=REPO, check=True)
    return REPO / "target" / "debug" / "sea-serve"
