"""bench/gpu.sh, the GPU benchmark, runs end to end: a dry run of its plumbing on the CPU
(debug binaries, one batch size and concurrency level, sea-tiny), so the script that a GPU
machine will run is known to work before one is lent. Its figures here mean nothing."""

import csv
import os
import subprocess
from pathlib import Path

from support import build_binaries

REPO = Path(__file__).resolve().parents[2]


def test_gpu_benchmark_dry_run_on_the_cpu_writes_every_table(tmp_path):
    build_binaries()  # sea-serve and sea-bench
    photo = tmp_path / "photo.jpg"
    photo.write_bytes((REPO / "fuzz/seeds/image/photo_coffee_baseline.jpg").read_bytes())
    env = dict(os.environ, SEA_BENCH_BIN="target/debug", SEA_BENCH_DEVICE="cpu",
               SEA_BENCH_ORT_LIB=".ort/libonnxruntime.so", SEA_BENCH_MODELS="tiny", SEA_BENCH_SECONDS="0.5",
               SEA_BENCH_LEVELS="2", SEA_BENCH_BATCHES="1,2", SEA_BENCH_PHOTO=str(photo),
               SEA_BENCH_OUT=str(tmp_path / "out"), SEA_BENCH_PYTHON="/nonexistent")
    r = subprocess.run(["bench/gpu.sh"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "no matplotlib here" in r.stderr
    out = tmp_path / "out"
    ceiling = list(csv.DictReader(open(out / "ceiling.csv")))
    assert [(x["system"], x["model"], x["batch"]) for x in ceiling] == [("raw-ort", "tiny", "1"), ("raw-ort", "tiny", "2")]
    assert all(float(x["images_per_s"]) > 0 for x in ceiling)
    load = list(csv.DictReader(open(out / "load.csv")))
    assert [(x["system"], x["protocol"]) for x in load] == [
        ("sea-serve", "http"), ("sea-serve", "grpc"), ("sea-serve-delay-2ms", "grpc")]
    assert all(int(x["requests"]) > 0 and x["errors"] == "0" and x["server_cpu_cores"] for x in load), load
    assert "device: cpu" in (out / "machine.txt").read_text()


def test_gpu_benchmark_says_what_is_missing(tmp_path):
    env = dict(os.environ, SEA_BENCH_BIN=str(tmp_path / "none"), SEA_BENCH_OUT=str(tmp_path / "out"))
    r = subprocess.run(["bench/gpu.sh"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert "missing" in r.stderr and "sea-serve" in r.stderr and "prepare them" in r.stderr
