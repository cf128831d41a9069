import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = ROOT / "sea-tiny"
REPO = ROOT.parent
sys.path.append(str(REPO / "tests" / "python"))  # support.py, shared with the server's tests
from support import Server, sea_serve_binary  # noqa: E402, F401
from support import pytest_runtest_logstart, pytest_runtest_makereport  # noqa: E402, F401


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


def export_run(run: Path, out: Path, data: Path, description: str, int8: bool, fp16: bool = False) -> dict:
    """Exports the checkpoint of a training run in `run` to the bundle `out` (test
    provenance); returns the ONNX-vs-PyTorch parity differences."""
    from sea import export as ex
    from sea.train import load_checkpoint

    model, ck, tok = load_checkpoint(run / "checkpoint.pt")
    prov = {"synthetic": True, "data": str(data), "split": "Seen", "config": ck["config"], "commit": "test",
            "metrics": [], "version": "0.0.1", "description": description}
    return ex.export(model, tok, out, ck["actions"], ck["objects"], [tuple(p) for p in ck["pairs"]], prov,
                     data, "Seen", int8=int8, fp16=fp16)
