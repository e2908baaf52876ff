"""terramesh.distributed on Ray's own local multi-node cluster (a head and a worker node, one CPU each, on
127.0.0.1 only, started and stopped here): the DSM of several sequences is byte-identical to the
single-process map of the same keyframes, also when the worker node is killed mid-run."""

import json
import os
import sys

import numpy as np
import pytest

# Before Ray is imported (it reads these once): loopback addresses only, no usage statistics.
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"

ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

import terramesh as tm  # noqa: E402
from terramesh import distributed  # noqa: E402

from conftest import cli  # noqa: E402

POINTS = 300  # the fixture's --counts
DSM_FILES = ("dsm.tif", "variance.tif", "dsm.json")
LOCAL = {"node_ip_address": "127.0.0.1", "num_cpus": 1, "include_dashboard": False}


@pytest.fixture(scope="module")
def cluster():
    # Nothing leaves this machine: every node on the loopback address (see the environment above).
    os.environ["RAY_ENABLE_UV_RUN_RUNTIME_ENV"] = "0"
    c = Cluster(initialize_head=True, head_node_args=dict(LOCAL, dashboard_host="127.0.0.1"))
    # The driver attaches to the head's raylet (the only one yet), so the worker node can be killed.
    ray.init(address=c.address, log_to_driver=False)
    c.add_node(**LOCAL)
    c.wait_for_nodes()
    assert c.address.startswith("127.0.0.1:"), c.address
    yield c
    ray.shutdown()
    c.shutdown()


def single_process(data, seqs, out):
    """The single-process map of `seqs` (keys in delivery order over them), through the same Rust Mapper."""
    m = tm.KeyframeMapper("init", keep_merged_mesh=False)
    key = 0
    for s in seqs:
        for kid in tm.Sequence(s, data.scale).ids():
            m.add(s, kid, key, data.scale, POINTS, False)
            key += 1
    m.take_map().write(out)
    return out


def same_dsm(a, b):
    for name in DSM_FILES:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_one_sequence_equals_terramesh_map(cluster, data, tmp_path):
    seq = data.sequences[0]
    ref = tmp_path / "cli"
    cli("map", seq, "--out", ref, "--method", "init", "--depth-scale", data.scale, "--points", POINTS, "--clean", "--no-merged-mesh")
    summary = distributed.map_sequences([seq], tmp_path / "ray", block_tiles=1, points=POINTS, clean=True)
    assert summary["fused"] == summary["keyframes"] == 4
    assert summary["mosaic"] == "cog"
    # The initialiser's map holds no refiner; report.json is the summary returned.
    assert summary["method"] == "init" and summary["refiner"] is None
    assert json.loads((tmp_path / "ray" / "report.json").read_text()) == json.loads(json.dumps(summary))
    same_dsm(ref, tmp_path / "ray")


def test_a_keyframe_without_sparse_depths_is_skipped_and_named_as_terramesh_map_names_it(cluster, data, tmp_path):
    import shutil

    from PIL import Image

    seq = tmp_path / "seq"
    shutil.copytree(data.sequences[0], seq)
    png = seq / f"Pcds_{POINTS}_gt" / "0001.png"
    h, w = np.asarray(Image.open(png)).shape[:2]
    Image.fromarray(np.zeros((h, w), np.uint16)).save(png)
    ref = tmp_path / "cli"
    cli("map", seq, "--out", ref, "--method", "init", "--depth-scale", data.scale, "--points", POINTS, "--clean", "--no-merged-mesh")
    summary = distributed.map_sequences([seq], tmp_path / "ray", block_tiles=1, points=POINTS, clean=True, depth_scale=data.scale)
    assert json.loads((ref / "report.json").read_text())["frames_skipped"] == summary["frames_skipped"] == ["0001"]
    assert (summary["keyframes"], summary["fused"]) == (4, 3)
    same_dsm(ref, tmp_path / "ray")
    # Reused from the partials, the skipped keyframe is still named.
    again = distributed.map_sequences([seq], tmp_path / "ray", block_tiles=1, points=POINTS, clean=True, depth_scale=data.scale)
    assert again["batches_reused"] == again["batches"] and again["frames_skipped"] == ["0001"]


def test_single_process_of_several_sequences_is_terramesh_map_of_them(data, tmp_path):
    seqs = data.sequences[:2]
    ref = tmp_path / "cli"
    cli("map", *seqs, "--out", ref, "--method", "init", "--depth-scale", data.scale, "--points", POINTS, "--clean", "--no-merged-mesh")
    same_dsm(ref, single_process(data, seqs, tmp_path / "single"))


def test_terramesh_map_ray_is_terramesh_map(cluster, data, tmp_path):
    seqs = data.sequences[:2]
    ref = tmp_path / "cli"
    args = ("--method", "init", "--depth-scale", data.scale, "--points", POINTS, "--clean")
    cli("map", *seqs, "--out", ref, *args, "--no-merged-mesh")
    os.environ.setdefault("TERRAMESH_PYTHON", sys.executable)
    cli("map", *seqs, "--out", tmp_path / "ray", *args, "--ray", cluster.address)
    same_dsm(ref, tmp_path / "ray")


def dsm(out):
    import tifffile

    return tifffile.imread(out / "dsm.tif").astype(np.float64)


def dsm_gap(a, b):
    """The largest height difference of two DSMs over the cells both cover (they must cover the same)."""
    x, y = dsm(a), dsm(b)
    assert x.shape == y.shape and np.array_equal(np.isnan(x), np.isnan(y))
    return float(np.nanmax(np.abs(x - y)))


def test_terramesh_map_ray_refines_with_the_gate_it_is_given(cluster, data, tmp_path):
    # --gate, --gate-tolerance and --passes reach the workers' refiner: each gives the DSM it gives without --ray,
    # up to float rounding (the workers run libtorch on one thread, the CLI on every core).
    seq = data.sequences[:1]
    args = ("--method", "refine", "--depth-scale", data.scale, "--points", POINTS, "--clean", "--device", "cpu")
    os.environ.setdefault("TERRAMESH_PYTHON", sys.executable)
    for name, gate in (("off", ("--gate", "off")), ("tight", ("--gate-tolerance", "0.01", "--passes", "1"))):
        cli("map", *seq, "--out", tmp_path / f"cli-{name}", *args, *gate, "--no-merged-mesh")
        cli("map", *seq, "--out", tmp_path / f"ray-{name}", *args, *gate, "--ray", cluster.address)
        assert dsm_gap(tmp_path / f"cli-{name}", tmp_path / f"ray-{name}") < 1e-3, name
        # Both report how much of the refiner the map holds, keyframe by keyframe, the same decisions.
        ours, theirs = (json.loads((tmp_path / f"{k}-{name}" / "report.json").read_text())["refiner"] for k in ("cli", "ray"))
        assert [k["id"] for k in ours["per_keyframe"]] == [k["id"] for k in theirs["per_keyframe"]] == tm.Sequence(seq[0], data.scale).ids()
        for a, b in zip(ours["per_keyframe"], theirs["per_keyframe"]):
            assert abs(a["kept"] - b["kept"]) < 1e-3 and abs(a["mean_offset_m"] - b["mean_offset_m"]) < 1e-3, (a, b)
            assert a["passes"] == b["passes"] == (1 if name == "tight" else 2), (a, b)
        assert ours["mostly_rejected"] == theirs["mostly_rejected"]
        assert abs(ours["mean_kept"] - theirs["mean_kept"]) < 1e-3
    report = lambda name: json.loads((tmp_path / f"ray-{name}" / "report.json").read_text())["refiner"]
    assert report("off")["mean_kept"] == 1.0 and report("tight")["mean_kept"] < 1.0
    assert dsm_gap(tmp_path / "ray-off", tmp_path / "ray-tight") > 1e-2
    # Run again into the same folder: every batch is reused from its partials, decisions included.
    again = cli("map", *seq, "--out", tmp_path / "ray-tight", *args, "--gate-tolerance", "0.01", "--passes", "1", "--ray", cluster.address)
    assert "refiner's offsets kept" in again.stderr, again.stderr
    summary = json.loads((tmp_path / "ray-tight" / "report.json").read_text())
    assert summary["batches_reused"] == summary["batches"] and summary["refiner"] == report("tight")
    # A bad tolerance is one error line before any work, and no output.
    bad = cli("map", *seq, "--out", tmp_path / "bad", *args, "--gate-tolerance", "0", "--ray", cluster.address, ok=False)
    assert bad.returncode != 0 and "tolerance" in bad.stderr, bad.stderr
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="gate"):
        distributed.map_sequences(seq, tmp_path / "bad", method="refine", gate="sometimes")
    with pytest.raises(ValueError, match="consensus"):
        distributed.map_sequences(seq, tmp_path / "bad", method="refine", consensus="twice")
    with pytest.raises(ValueError, match="passes"):
        distributed.map_sequences(seq, tmp_path / "bad", method="refine", passes=0)


def test_several_sequences_with_the_worker_killed(cluster, data, tmp_path):
    seqs = data.sequences[:2]
    ref = tmp_path / "cli"
    cli("map", *seqs, "--out", ref, "--method", "init", "--depth-scale", data.scale, "--points", POINTS, "--clean", "--no-merged-mesh")
    killed = []

    def kill_worker(done, total):
        # After the first keyframe: the worker node dies with its tasks; Ray retries them on the head.
        if not killed:
            worker = list(cluster.worker_nodes)
            assert len(worker) == 1
            cluster.remove_node(worker[0], allow_graceful=False)
            killed.append(done)

    summary = distributed.map_sequences(seqs, tmp_path / "ray", block_tiles=1, points=POINTS, clean=True, progress=kill_worker)
    assert killed == [1]
    assert summary["fused"] == summary["keyframes"] == 8
    same_dsm(ref, tmp_path / "ray")
    # The worker node is gone; the tile COGs and the VRT mosaic of the next run cover the same cells.
    vrt = distributed.map_sequences(seqs, tmp_path / "vrt", block_tiles=1, points=POINTS, clean=True, mosaic="vrt")
    assert (tmp_path / "vrt" / "dsm.vrt").is_file() and vrt["tiles"] == summary["tiles"]
    assert vrt["frame_factors"] == summary["frame_factors"]


def test_batches_of_keyframes_and_a_driver_that_died_give_the_same_dsm(cluster, data, tmp_path):
    seqs = data.sequences[:2]
    ref = tmp_path / "cli"
    cli("map", *seqs, "--out", ref, "--method", "init", "--depth-scale", data.scale, "--points", POINTS, "--clean", "--no-merged-mesh")
    # Three keyframes per task (the last batch holds the remaining two).
    s = distributed.map_sequences(seqs, tmp_path / "b3", block_tiles=1, points=POINTS, clean=True, batch=3)
    assert (s["batch"], s["batches"], s["batches_reused"], s["fused"]) == (3, 3, 0, 8)
    same_dsm(ref, tmp_path / "b3")

    class DriverDied(Exception):
        pass

    def die(done, total):
        raise DriverDied(f"{done} of {total}")

    out = tmp_path / "resumed"
    with pytest.raises(DriverDied):
        distributed.map_sequences(seqs, out, block_tiles=1, points=POINTS, clean=True, batch=2, progress=die)
    assert not (out / "dsm.tif").exists()
    # Run again into the same partials: finished batches are reused, the rest redone, the same DSM.
    s = distributed.map_sequences(seqs, out, block_tiles=1, points=POINTS, clean=True, batch=2)
    assert s["batches"] == 4 and s["batches_reused"] >= 1, s
    assert s["fused"] == 8
    same_dsm(ref, out)
    # A sequence whose files were rewritten since (the same bytes, by a rename, as every writer of the
    # layout does) is redone; the other's batches are reused.
    cams = seqs[1] / "Cams" / "0000.txt"
    tmp = cams.with_name(".0000.txt.tmp")
    tmp.write_bytes(cams.read_bytes())
    os.replace(tmp, cams)
    s = distributed.map_sequences(seqs, out, block_tiles=1, points=POINTS, clean=True, batch=2)
    assert s["batches_reused"] == 2, s
    same_dsm(ref, out)
    # Other options (here the mesh grid) are other work: nothing is reused.
    s = distributed.map_sequences(seqs, out, block_tiles=1, points=POINTS, clean=True, batch=2, grid=24)
    assert s["batches_reused"] == 0
    with pytest.raises(ValueError, match="batch must be >= 1"):
        distributed.map_sequences(seqs, tmp_path / "bad", batch=0)
