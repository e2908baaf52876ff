"""Fixtures of the Python package's tests: the `terramesh` binaries that `cargo test --release` built
(TERRAMESH_BIN, set by `cargo xtask test`) and a small generated dataset (no SfM: a few seconds)."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]


def binary(name: str) -> Path:
    default = ROOT / "target" / "release" / "terramesh"
    path = Path(os.environ.get("TERRAMESH_BIN", default)).parent / name
    if not path.exists():
        pytest.fail(f"{path} is missing: run `cargo build --release -p terramesh -p terramesh-synth` (or `cargo xtask test`)")
    return path


def cli(*args: object, ok: bool = True) -> subprocess.CompletedProcess:
    """Runs `terramesh ARGS`; with ok, fails the test unless it exits 0."""
    out = subprocess.run([str(binary("terramesh")), *map(str, args)], capture_output=True, text=True)
    if ok and out.returncode != 0:
        pytest.fail(f"terramesh {' '.join(map(str, args))} failed:\n{out.stderr}")
    return out


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """V (n, 3) float64 and F (m, 3) uint32 of an OBJ that `terramesh` wrote (shortest round-trip floats,
    so the values are exactly the f64 the Rust path computed)."""
    v, f = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if parts and parts[0] == "v":
            v.append([float(x) for x in parts[1:4]])
        elif parts and parts[0] == "f":
            f.append([int(p.split("/")[0]) - 1 for p in parts[1:4]])
    return np.array(v, dtype=np.float64), np.array(f, dtype=np.uint32)


class Data:
    """The generated dataset: root, depth scale, its test sequences."""

    def __init__(self, root: Path):
        self.root = root
        manifest = json.loads((root / "manifest.json").read_text())
        self.scale = manifest.get("config", {}).get("camera", {}).get("depth_scale", manifest.get("depth_scale"))
        self.sequences = sorted(p for p in (root / "test").iterdir() if p.is_dir())


@pytest.fixture(scope="session")
def data(tmp_path_factory) -> Data:
    root = tmp_path_factory.mktemp("tiny")
    gen = [str(binary("terramesh-gen-dataset")), "--out", str(root), "--preset", "tiny", "--no-sfm", "--size", "64"]
    gen += ["--train", "0", "--val", "0", "--test", "2", "--per-row", "2", "--rows", "2", "--counts", "300"]
    out = subprocess.run(gen, capture_output=True, text=True)
    if out.returncode != 0:
        pytest.fail(f"terramesh-gen-dataset failed:\n{out.stderr}")
    return Data(root)
