"""City-scale maps on Ray: many sequences, many machines, the DSM of one ``terramesh map``.

``map_sequences(sequences, out, **map_options)`` runs ``terramesh map``'s keyframe pipeline (the same Rust
``Mapper``, through ``KeyframeMapper``) as Ray tasks and reduces the robust map per tile block:

1. plan (driver, cheap): every keyframe of every sequence gets its global key (delivery order over the
   sequences as given, skipped keyframes included) and, unless ``resolution`` is given, the map resolution
   is the one the first keyframe with enough sparse depths decides (``KeyframeMapper.resolution_for``);
2. keyframe tasks (``num_cpus=1``, libtorch at one thread), each a batch of ``batch`` consecutive
   keyframes (a task costs a scheduling round trip and a refiner load, more than a small keyframe):
   reconstruct and fuse the batch's keyframes into one map, split it by tile block (``block_tiles`` x
   ``block_tiles`` tiles of 64 x 64 cells) and write one partial per block it touched to
   ``partials/kf/KEY/BX_BY.tmm`` (KEY: the batch's first keyframe), then ``done.json`` naming them and
   holding the refiner's decision for each keyframe and the keyframes skipped; the task returns only
   the block names, those decisions and skips, so the blocks each batch touches are planned by the
   keyframes themselves. A driver that died is run again with the same ``partials``: batches whose
   ``done.json`` matches are not redone;
3. block reduce tasks: merge a block's partials (``Map.merge``: order-free) into ``partials/block/BX_BY.tmm``
   and its frame-gate evidence into ``BX_BY.gate``;
4. the frame gate (driver, cheap): the factors the gate evidence of all blocks decides, which are the
   factors of the whole map (``Map.gate_factors``);
5. block finish tasks: each block with the pinned factors writes its COG tile to ``tiles/BX_BY/``;
6. the mosaic: with ``mosaic="cog"`` (the default when the map has at most ``small_tiles`` tiles) the
   blocks are merged in the driver and ``out`` receives ``dsm.tif``, ``variance.tif``, ``dsm.json`` ...
   byte-identical to single-process ``terramesh map SEQ... --no-merged-mesh``; with ``mosaic="vrt"``
   ``out/dsm.vrt`` and ``out/variance.vrt`` reference the tiles and nothing is gathered in one process;
7. ``out/report.json``: the run's summary (what ``map_sequences`` returns), with the refiner's decisions
   per keyframe in ``terramesh map``'s report.json form (how much of the learned refiner the map holds).

Partials are kept after the run: mapping the same keyframes with the same options into the same
``partials`` again (after a crash of the driver, say) reuses every finished batch; a sequence whose files
changed since is redone. Delete the folder, or pass another ``partials``, to start from nothing.

Partials live on disk or object storage (``partials``: a local folder or any fsspec URL such as
``s3://bucket/run``), never in Ray's object store; each file is written whole (a temporary name, then a
rename), so a worker that dies loses only its own unfinished task, which Ray retries.
"""

from __future__ import annotations

import json
import math
import os
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable

from . import _native

__all__ = ["map_sequences"]

TILE_CELLS = 64


def _fs(url: str):
    """The fsspec filesystem and path of `url` (a local path or `proto://...`)."""
    import fsspec

    return fsspec.core.url_to_fs(url)


def _join(base: str, *parts: str) -> str:
    return "/".join([base.rstrip("/"), *parts])


def _write(url: str, data: bytes) -> None:
    """Writes `data` to `url` whole: a temporary name beside it, then a rename (object stores: one put)."""
    fs, path = _fs(url)
    parent = path.rsplit("/", 1)[0]
    fs.makedirs(parent, exist_ok=True)
    from fsspec.implementations.local import LocalFileSystem

    if isinstance(fs, LocalFileSystem):
        tmp = f"{path}.tmp-{uuid.uuid4().hex}"
        with fs.open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    else:
        with fs.open(path, "wb") as f:
            f.write(data)


def _read(url: str) -> bytes:
    fs, path = _fs(url)
    with fs.open(path, "rb") as f:
        return f.read()


def _depth_scale(seq: Path) -> float:
    """The depth scale of a generated sequence (`split/seq`): the dataset's manifest.json, as `terramesh map`."""
    manifest = seq.parent.parent / "manifest.json"
    try:
        m = json.loads(manifest.read_text())
    except (OSError, ValueError) as e:
        raise _native.TerraMeshError(f"no depth_scale given and cannot read {manifest}: {e}") from None
    scale = m.get("config", {}).get("camera", {}).get("depth_scale", m.get("depth_scale"))
    if not isinstance(scale, (int, float)):
        raise _native.TerraMeshError(f"{manifest} has no numeric `depth_scale`; pass depth_scale=")
    return float(scale)


_REFINERS: dict[tuple[str | None, str, float | None, str, int | None], Any] = {}
_GATES = tuple(_native.GATE_MODES)
_CONSENSUS = tuple(_native.CONSENSUS_MODES)


def _mapper(opts: dict[str, Any]) -> _native.KeyframeMapper:
    refiner = None
    if opts["method"] == "refine":
        # One load per worker process and refiner setting, not per task.
        key = (opts.get("model"), opts.get("gate", "per-vertex"), opts.get("gate_tolerance"), opts.get("consensus", "mirror"), opts.get("passes"), opts.get("turns"))
        if key not in _REFINERS:
            _REFINERS[key] = _native.Refiner(key[0], device="cpu", gate=key[1], gate_tolerance=key[2], consensus=key[3], passes=key[4], turns=key[5])
        refiner = _REFINERS[key]
    return _native.KeyframeMapper(
        opts["method"], resolution=opts["resolution"], fusion="robust", grid=opts["grid"], epsg=opts["epsg"], keep_merged_mesh=False, refiner=refiner
    )


def _stamp(seq: str) -> int:
    """When a sequence's files last changed: the newest modification time of its folder and the folders
    in it (every file is written by a rename, which touches the folder that holds it)."""
    p = Path(seq)
    return max([p.stat().st_mtime_ns] + [c.stat().st_mtime_ns for c in p.iterdir() if c.is_dir()])


def _batch_record(opts: dict[str, Any], batch: list[tuple[str, str, int, float]]) -> dict[str, Any]:
    """What a batch's ``done.json`` must hold to be reused: its keyframes, the state of their sequences'
    files, and every option they depend on."""
    keep = {k: v for k, v in opts.items() if k not in ("model", "stamps")}
    keep["model"] = str(opts.get("model"))
    stamps = {seq: opts["stamps"][seq] for seq, _, _, _ in batch}
    return {"keyframes": [[seq, kid, key, scale] for seq, kid, key, scale in batch], "options": keep, "stamps": stamps}


def _done_record(partials: str, opts: dict[str, Any], batch: list[tuple[str, str, int, float]]) -> dict[str, Any] | None:
    """The ``done.json`` of a batch an earlier run finished with the same keyframes and options, else None."""
    try:
        done = json.loads(_read(_join(partials, "kf", f"{batch[0][2]:09d}", "done.json")))
    except (OSError, ValueError):
        return None
    if {k: done.get(k) for k in ("keyframes", "options", "stamps")} != _batch_record(opts, batch):
        return None
    if not (isinstance(done.get("refiner"), list) and isinstance(done.get("skipped"), list)):
        return None  # written before batches recorded the refiner's decisions and the skipped keyframes
    return done


def _keyframe_task(opts: dict[str, Any], batch: list[tuple[str, str, int, float]], partials: str) -> tuple[int, int, list[str], list[list[Any]], list[int], str, int]:
    """Reconstructs and fuses a batch of keyframes into one map, writes one partial per tile block it
    touched and then ``done.json``; returns (first key, keyframes fused, block names, the refiner's
    decision per fused keyframe as [key, decision], the keys of the keyframes skipped, node id, the
    worker's peak resident memory in KiB)."""
    import resource

    import ray

    if opts["method"] == "refine":
        import torch

        torch.set_num_threads(1)
    m = _mapper(opts)
    decisions = []
    skipped = []
    for seq, kid, key, scale in batch:
        why = m.add(seq, kid, key, scale, opts["points"], opts["noisy"])
        if why is not None:
            skipped.append(key)
            continue
        decision = m.refiner_decision()
        if decision is not None:
            decisions.append([key, decision])
    node = ray.get_runtime_context().get_node_id()
    first = batch[0][2]
    part = m.take_map()
    fused = part.frames if part is not None else 0
    blocks: dict[str, list[tuple[int, int]]] = {}
    if fused:
        whole = part.to_bytes()
        b = opts["block_tiles"]
        for tx, ty in part.tiles():
            blocks.setdefault(f"{tx // b}_{ty // b}", []).append((tx, ty))
        for name, tiles in sorted(blocks.items()):
            piece = _native.Map.from_bytes(whole)
            piece.retain_tiles(tiles)
            _write(_join(partials, "kf", f"{first:09d}", f"{name}.tmm"), piece.to_bytes())
    record = dict(_batch_record(opts, batch), blocks=sorted(blocks), fused=fused, refiner=decisions, skipped=skipped)
    _write(_join(partials, "kf", f"{first:09d}", "done.json"), json.dumps(record).encode())
    return first, fused, sorted(blocks), decisions, skipped, node, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _reduce_task(partials: str, block: str, keys: list[int]) -> str:
    """Merges the partials of `block` (from the batches whose first keys are `keys`) into its state and
    gate evidence."""
    acc = None
    for key in keys:
        piece = _native.Map.from_bytes(_read(_join(partials, "kf", f"{key:09d}", f"{block}.tmm")))
        if acc is None:
            acc = piece
        else:
            acc.merge(piece)
    _write(_join(partials, "block", f"{block}.tmm"), acc.to_bytes())
    _write(_join(partials, "block", f"{block}.gate"), acc.gate_samples())
    return block


def _finish_task(partials: str, block: str, factors: dict[int, float], tiles_dir: str, cog: bool) -> int:
    """Writes `block`'s COG tile with the whole map's frame factors."""
    m = _native.Map.from_bytes(_read(_join(partials, "block", f"{block}.tmm")))
    m.pin_frame_factors(factors)
    out = Path(tiles_dir) / block
    m.write_cog(out, cog=cog, merged_mesh=False)
    return len(m.tiles())


def _vrt(out: Path, tiles: list[Path], name: str) -> Path:
    """A GDAL VRT mosaic of the tiles' `name`.tif (each tile's placement from its dsm.json)."""
    metas = [json.loads((t / "dsm.json").read_text()) for t in tiles]
    res = metas[0]["resolution_m"]
    x0 = min(m["origin_x"] for m in metas)
    y0 = max(m["origin_y"] for m in metas)
    x1 = max(m["origin_x"] + m["width"] * res for m in metas)
    y1 = min(m["origin_y"] - m["height"] * res for m in metas)
    w, h = round((x1 - x0) / res), round((y0 - y1) / res)
    ox, oy = metas[0].get("crs_origin_m", [0.0, 0.0])
    lines = [f'<VRTDataset rasterXSize="{w}" rasterYSize="{h}">']
    crs = metas[0].get("crs")
    if crs:
        lines.append(f"  <SRS>{crs}</SRS>")
    lines.append(f"  <GeoTransform>{x0 + ox!r}, {res!r}, 0, {y0 + oy!r}, 0, {-res!r}</GeoTransform>")
    lines.append('  <VRTRasterBand dataType="Float32" band="1">')
    lines.append(f"    <NoDataValue>{metas[0]['nodata']!r}</NoDataValue>")
    for t, m in sorted(zip(tiles, metas), key=lambda p: p[0].name):
        col, row = round((m["origin_x"] - x0) / res), round((y0 - m["origin_y"]) / res)
        rel = os.path.relpath(t / f"{name}.tif", out)
        lines += [
            "    <SimpleSource>",
            f'      <SourceFilename relativeToVRT="1">{rel}</SourceFilename>',
            "      <SourceBand>1</SourceBand>",
            f'      <SrcRect xOff="0" yOff="0" xSize="{m["width"]}" ySize="{m["height"]}"/>',
            f'      <DstRect xOff="{col}" yOff="{row}" xSize="{m["width"]}" ySize="{m["height"]}"/>',
            "    </SimpleSource>",
        ]
    lines += ["  </VRTRasterBand>", "</VRTDataset>", ""]
    path = out / f"{name}.vrt"
    tmp = path.with_suffix(".vrt.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, path)
    return path


def map_sequences(
    sequences: Iterable[str | os.PathLike],
    out: str | os.PathLike,
    *,
    method: str = "init",
    resolution: float | None = None,
    depth_scale: float | None = None,
    points: int = 1000,
    clean: bool = False,
    grid: int = 32,
    epsg: int | None = None,
    model: str | None = None,
    gate: str = "per-vertex",
    gate_tolerance: float | None = None,
    consensus: str = "mirror",
    passes: int | None = None,
    turns: int | None = None,
    address: str | None = None,
    partials: str | None = None,
    block_tiles: int = 4,
    mosaic: str | None = None,
    small_tiles: int = 256,
    cog: bool = False,
    batch: int | None = None,
    max_retries: int = 4,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Maps `sequences` (folders in the TerrainMesh layout, in delivery order) into one robust map on Ray.

    The options mean what ``terramesh map``'s flags of the same names mean (``clean``: the noiseless
    sparse depths; ``model``, ``gate``, ``gate_tolerance``, ``consensus``, ``passes``, ``turns``: the refiner's, as for ``Refiner``, used with
    ``method="refine"``, which runs on the workers' CPUs). ``address``: the Ray cluster (None: the one this process is connected to, or a new
    local one). ``partials``: where partials live (default ``out/.partials``; any fsspec URL). ``mosaic``:
    "cog" (one DSM, byte-identical to ``terramesh map``; the default up to ``small_tiles`` tiles) or "vrt".
    ``cog``: the single mosaic's and the tiles' GeoTIFFs cloud-optimised. ``batch``: keyframes per task
    (default: enough for about four tasks per CPU of the cluster, at most 64). ``progress(done, total)``
    is called in this process after each keyframe task with the keyframes done so far. Returns a summary
    (method, keyframes, fused, the keyframes skipped (named as ``terramesh map`` names them), batches and
    how many were reused from an earlier run, blocks, tiles, frame factors, seconds per phase, the nodes
    that ran keyframe tasks, and with ``method="refine"`` the ``refiner``'s decisions as ``terramesh
    map``'s report.json gives them, else None), also written to ``out/report.json``.
    """
    import ray

    seqs = [Path(s) for s in sequences]
    if not seqs:
        raise _native.TerraMeshError("no sequences to map")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise _native.TerraMeshError(f"--out {out} is a file; it must name a folder (replaced as a whole)")
    if block_tiles < 1:
        raise ValueError(f"block_tiles must be >= 1, got {block_tiles}")
    if batch is not None and batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if mosaic not in (None, "cog", "vrt"):
        raise ValueError(f"mosaic must be 'cog' or 'vrt', got {mosaic!r}")
    if gate.lower() not in _GATES:
        raise ValueError(f"gate must be one of off, global, per-vertex, got {gate!r}")
    if gate_tolerance is not None and not (math.isfinite(gate_tolerance) and gate_tolerance > 0):
        raise ValueError(f"gate_tolerance must be a positive number, got {gate_tolerance!r}")
    if consensus.lower() not in _CONSENSUS:
        raise ValueError(f"consensus must be one of off, mirror, got {consensus!r}")
    if passes is not None and not (isinstance(passes, int) and 1 <= passes <= 8):
        raise ValueError(f"passes must be an integer from 1 to 8, got {passes!r}")
    if turns is not None and turns not in (1, 2, 4):
        raise ValueError(f"turns must be 1, 2 or 4, got {turns!r}")
    if method == "refine" and model is None:
        model = os.environ.get("TERRAMESH_MODEL")
    partials = partials or str(out / ".partials")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    # 1. Plan: keys, depth scales, resolution.
    jobs = []
    for seq in seqs:
        scale = depth_scale if depth_scale is not None else _depth_scale(seq)
        for kid in _native.Sequence(seq, scale).ids():
            jobs.append((str(seq), kid, len(jobs), scale))
    opts = {"method": method, "resolution": resolution, "grid": grid, "epsg": epsg, "model": model, "gate": gate.lower(), "gate_tolerance": gate_tolerance, "consensus": consensus.lower(), "passes": passes, "turns": turns, "points": points, "noisy": not clean, "block_tiles": block_tiles}
    opts["stamps"] = {str(seq): _stamp(str(seq)) for seq in seqs}
    if resolution is None:
        probe = _native.KeyframeMapper(method, grid=grid) if method != "refine" else _native.KeyframeMapper("init", grid=grid)
        for seq, kid, _, scale in jobs:
            r = probe.resolution_for(seq, kid, scale, points, not clean)
            if r is not None:
                opts["resolution"] = r
                break
        else:
            raise _native.TerraMeshError("no keyframe has 3 or more sparse depths: nothing to map")

    if address is not None or not ray.is_initialized():
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    keyframe_task = ray.remote(num_cpus=1, max_retries=max_retries)(_keyframe_task)
    reduce_task = ray.remote(num_cpus=1, max_retries=max_retries)(_reduce_task)
    finish_task = ray.remote(num_cpus=1, max_retries=max_retries)(_finish_task)
    t_plan = time.perf_counter()

    # 2. Keyframes as tasks, in batches; batches an earlier run of the same plan finished are reused.
    if batch is None:
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        batch = min(64, max(1, -(-len(jobs) // (4 * cpus))))
    batches = [jobs[i : i + batch] for i in range(0, len(jobs), batch)]
    touched: dict[str, list[int]] = {}
    nodes: dict[str, int] = {}
    fused = 0
    done = 0
    peak_kib = 0
    sizes = {b[0][2]: len(b) for b in batches}
    pending = []
    reused = 0
    decided: dict[int, dict[str, Any]] = {}
    skipped: set[int] = set()
    for b in batches:
        record = _done_record(partials, opts, b)
        if record is None:
            pending.append(keyframe_task.remote(opts, b, partials))
            continue
        reused += 1
        done += len(b)
        fused += int(record.get("fused", 0))
        decided.update((key, d) for key, d in record["refiner"])
        skipped.update(record["skipped"])
        for name in record["blocks"]:
            touched.setdefault(name, []).append(b[0][2])
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        first, n_fused, blocks, decisions, skips, node, rss_kib = ray.get(ready[0])
        decided.update((key, d) for key, d in decisions)
        skipped.update(skips)
        peak_kib = max(peak_kib, rss_kib)
        done += sizes[first]
        nodes[node] = nodes.get(node, 0) + sizes[first]
        fused += n_fused
        for b in blocks:
            touched.setdefault(b, []).append(first)
        if progress is not None:
            progress(done, len(jobs))
    if not touched:
        raise _native.TerraMeshError("no keyframe could be fused: nothing to map")
    t_kf = time.perf_counter()

    # 3. Reduce per block; 4. the frame gate of the whole map.
    blocks = sorted(touched)
    ray.get([reduce_task.remote(partials, b, sorted(touched[b])) for b in blocks])
    probe_map = _native.Map(opts["resolution"], "robust", epsg=epsg)
    factors = probe_map.gate_factors([_read(_join(partials, "block", f"{b}.gate")) for b in blocks])
    t_reduce = time.perf_counter()

    # 5. COG tiles per block.
    tiles_dir = out / "tiles"
    n_tiles = sum(ray.get([finish_task.remote(partials, b, factors, str(tiles_dir), cog) for b in blocks]))
    t_tiles = time.perf_counter()

    # 6. The mosaic.
    kind = mosaic or ("cog" if n_tiles <= small_tiles else "vrt")
    if kind == "cog":
        states = None
        for b in blocks:
            m = _native.Map.from_bytes(_read(_join(partials, "block", f"{b}.tmm")))
            if states is None:
                states = m
            else:
                states.merge(m)
        states.pin_frame_factors(factors)
        states.frames = fused
        states.write_cog(out, cog=cog, merged_mesh=False)
    else:
        tiles = [tiles_dir / b for b in blocks]
        _vrt(out, tiles, "dsm")
        _vrt(out, tiles, "variance")
    t_end = time.perf_counter()
    # The refiner's decisions, named as terramesh map names keyframes (SEQ/ID when there are several).
    names = {key: (f"{Path(seq).name}/{kid}" if len(seqs) > 1 else kid) for seq, kid, key, _ in jobs}
    refiner = _native.refiner_summary([(names[key], decided[key]) for key in sorted(decided)])
    summary = {
        "method": method,
        "keyframes": len(jobs),
        "fused": fused,
        "frames_skipped": [names[key] for key in sorted(skipped)],
        "batch": batch,
        "batches": len(batches),
        "batches_reused": reused,
        "resolution_m": opts["resolution"],
        "blocks": blocks,
        "tiles": n_tiles,
        "mosaic": kind,
        "frame_factors": factors,
        "nodes": nodes,
        "worker_peak_rss_mib": peak_kib / 1024,
        "seconds": {"plan": t_plan - t0, "keyframes": t_kf - t_plan, "reduce": t_reduce - t_kf, "tiles": t_tiles - t_reduce, "mosaic": t_end - t_tiles, "total": t_end - t0},
        "refiner": refiner,
    }
    _write(str(out / "report.json"), json.dumps(summary, indent=2).encode())
    return summary
