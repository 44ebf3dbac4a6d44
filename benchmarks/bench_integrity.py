"""What the store's integrity costs: per-chunk CRC-32C checksums and manifests,
against plain xarray/zarr, measured in one run (ratios from the same run).

    python benchmarks/bench_integrity.py [--repeat 5] [--dir /tmp]

1. A lobe cache of the paper's size: 2801 loads (0..1400 N, step 0.5 N) x 251
   speeds, 3 float64 variables (16.9 MB of values), synthetic values with full
   mantissas and some NaN like the real ones.
   - write: ``store.write_atomic`` (zstd + CRC-32C per chunk, consolidated
     metadata, ``manifest.json`` with the size and CRC-32C of every file,
     written to a temporary directory and renamed) vs plain
     ``Dataset.to_zarr`` (zarr 3's default zstd, consolidated, in place);
   - verify + open: ``store.open_dataset`` (the manifest checked file by file,
     then opened and loaded into memory, as the stages read a cache) vs plain
     ``xr.open_zarr(...).load()``.
2. The time-domain sweep on the paper's grid: 91 chip widths x 101 speeds in
   blocks of 16 x 16 (42 blocks, 7 variables + ``done``):
   - template: ``sweep.write_template`` (checksummed, with its manifest,
     renamed into place) vs plain ``to_zarr`` of the same template;
   - every block written: ``regions.RegionWriter`` (every chunk written, also
     one equal to the fill value, with its CRC-32C; data first, then done) vs
     plain zarr region writes of the same blocks (default codec, empty chunks
     skipped); the difference per block is the per-block overhead;
   - the resume check of a finished store (``sweep.state``: metadata against
     the manifest, every done block's chunk files read back and checked), and
     ``sweep.finish`` (consolidation with the manifest kept in step).

Each time is the median of ``--repeat`` runs (fresh directories; the page
cache is warm, as in a pipeline run that reads what it just wrote).
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import xarray as xr  # noqa: E402

from pipeline import regions, store, sweep  # noqa: E402
from pipeline.timedomain import VARIABLES  # noqa: E402


def cores() -> str:
    n = os.cpu_count()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = n
    return f"{n} cores ({usable} usable by this process)"


def timed(fn, repeat, setup=None):
    """Median wall time (s) of ``fn()`` over ``repeat`` runs, ``setup()`` before each (not timed)."""
    times = []
    for _ in range(repeat):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def size(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


# ---------------------------------------------------------------------------
# 1. the lobe cache
# ---------------------------------------------------------------------------
def lobe_cache() -> xr.Dataset:
    rng = np.random.default_rng(0)
    load = np.round(np.arange(2801) * 0.5, 9)
    speed = np.arange(3000.0, 6000.0 + 1e-9, 12.0)
    L, S = np.meshgrid(load, speed, indexing="ij")
    b_lim = 1.2 + 0.6 * np.sin(S / 47.0 + L / 300.0) ** 2 + 1e-3 * rng.standard_normal(L.shape)
    b_lim[rng.random(L.shape) < 0.01] = np.inf
    f_ch = 76.0 + 20.0 * np.cos(S / 90.0) + L / 100.0 + 1e-2 * rng.standard_normal(L.shape)
    f_ch[~np.isfinite(b_lim)] = np.nan
    third = np.abs(np.sin(S / 13.0) * np.cos(L / 70.0)) + rng.random(L.shape) * 1e-6
    dims = ("load", "spindle_speed")
    return xr.Dataset(
        {"b_lim": store.variable(dims, b_lim, "mm", "limiting chip width"),
         "chatter_frequency": store.variable(dims, f_ch, "Hz", "chatter frequency"),
         "lobe_phase": store.variable(dims, third, "1", "a third float variable")},
        coords={"load": store.variable("load", load, "N", "tool X-force"),
                "spindle_speed": store.variable("spindle_speed", speed, "rpm", "spindle speed")},
        attrs={"stage": "lobes", "input_key": "bench"})


def bench_cache(base: Path, repeat: int) -> list[tuple]:
    ds = lobe_cache()
    ours, plain = base / "ours.zarr", base / "plain.zarr"

    def clear(*paths):
        def run():
            for p in paths:
                shutil.rmtree(p, ignore_errors=True)
        return run

    w_ours = timed(lambda: store.write_atomic(ds.copy(), ours), repeat, clear(ours))
    w_plain = timed(lambda: ds.to_zarr(plain, mode="w", zarr_format=3, consolidated=True), repeat, clear(plain))
    # the parts of ours: the checksummed zarr write, the manifest (every file read back and summed)
    enc = store.checksummed_encoding(ds)
    w_codec = timed(lambda: ds.to_zarr(base / "codec.zarr", mode="w", zarr_format=3, consolidated=True,
                                       encoding=enc), repeat, clear(base / "codec.zarr"))
    t_manifest = timed(lambda: store.write_manifest(ours), repeat)
    r_ours = timed(lambda: store.open_dataset(ours), repeat)
    r_plain = timed(lambda: xr.open_zarr(plain, consolidated=None, chunks=None).load(), repeat)
    t_verify = timed(lambda: store.verify(ours), repeat)
    r_nocheck = timed(lambda: store.open_dataset(ours, check=False), repeat)
    n_files = len(store.read_manifest(ours)["files"])
    mb = ds.nbytes / 1e6
    return [
        ("lobe cache: write", w_ours, w_plain, f"{mb:.1f} MB of values; {size(ours) / 1e6:.2f} MB vs "
                                                f"{size(plain) / 1e6:.2f} MB on disk"),
        ("  of which checksummed to_zarr", w_codec, w_plain, "zstd + crc32c codec vs zstd"),
        ("  of which manifest.json", t_manifest, None, f"{n_files} files read back and summed"),
        ("lobe cache: verify + open + load", r_ours, r_plain, "as the stages read a cache"),
        ("  of which verify (manifest)", t_verify, None, ""),
        ("  open + load (checksums on read)", r_nocheck, r_plain, "crc32c decode vs none"),
    ]


# ---------------------------------------------------------------------------
# 2. the sweep
# ---------------------------------------------------------------------------
def sweep_blocks(chip_width, spindle_speed, chunk):
    rng = np.random.default_rng(1)
    out = []
    for rows, cols in sweep.blocks(chip_width.size, spindle_speed.size, chunk):
        shape = (rows.stop - rows.start, cols.stop - cols.start)
        res = {}
        for name, (dtype, _, _) in VARIABLES.items():
            res[name] = rng.random(shape) * 1e-5 if dtype == "f8" else rng.random(shape) < 0.5
        res["chatter_frequency"][res["stable"]] = np.nan
        out.append((rows, cols, res))
    return out


def bench_sweep(base: Path, repeat: int) -> list[tuple]:
    import zarr

    chip_width = np.round(np.arange(0.5, 5.0 + 1e-9, 0.05), 9)
    spindle_speed = np.arange(3000.0, 6000.0 + 1e-9, 30.0)
    chunk = 16
    work = sweep_blocks(chip_width, spindle_speed, chunk)
    n_blocks = len(work)
    tpl = sweep.template(VARIABLES, chip_width, spindle_speed)
    tpl.attrs.update({"stage": "timedomain", "input_key": "bench", "complete": False})
    ours, plain = base / "sweep-ours.zarr", base / "sweep-plain.zarr"

    def write_plain_template():
        enc = {name: {"chunks": (chunk, chunk)} for name in tpl.data_vars}
        for name in tpl.data_vars:
            if tpl[name].dtype.kind == "f":
                enc[name]["_FillValue"] = np.nan
        tpl.to_zarr(plain, mode="w", zarr_format=3, consolidated=False, encoding=enc)

    def fresh(path, writer):
        def run():
            shutil.rmtree(path, ignore_errors=True)
            writer()
        return run

    t_tpl_ours = timed(lambda: sweep.write_template(tpl.copy(), ours, chunk), repeat,
                       lambda: shutil.rmtree(ours, ignore_errors=True))
    t_tpl_plain = timed(write_plain_template, repeat, lambda: shutil.rmtree(plain, ignore_errors=True))

    def blocks_ours():
        w = regions.RegionWriter(ours, VARIABLES)
        for rows, cols, res in work:
            w.write(res, (rows, cols))

    def blocks_plain():
        g = zarr.open_group(str(plain), mode="r+", zarr_format=3)
        arrays = {name: g[name] for name in (*VARIABLES, "done")}
        for rows, cols, res in work:
            for name in VARIABLES:
                arrays[name][rows, cols] = res[name]
            arrays["done"][rows, cols] = np.ones((rows.stop - rows.start, cols.stop - cols.start), dtype=bool)

    t_blk_ours = timed(blocks_ours, repeat, fresh(ours, lambda: sweep.write_template(tpl.copy(), ours, chunk)))
    t_blk_plain = timed(blocks_plain, repeat, fresh(plain, write_plain_template))
    t_state = timed(lambda: sweep.state(ours, VARIABLES, repair=False), repeat)
    t_read_plain = timed(lambda: xr.open_zarr(plain, consolidated=False, chunks=None).load(), repeat)

    def finish_setup():
        shutil.rmtree(ours, ignore_errors=True)
        sweep.write_template(tpl.copy(), ours, chunk)
        blocks_ours()

    t_finish = timed(lambda: sweep.finish(ours, complete=True), repeat, finish_setup)
    t_consolidate = timed(lambda: zarr.consolidate_metadata(str(plain)), repeat)
    st = sweep.state(ours, VARIABLES, repair=False)
    assert bool(st.done.all()) and not st.damaged
    per_block = (t_blk_ours - t_blk_plain) / n_blocks
    cells = chip_width.size * spindle_speed.size
    return [
        ("sweep: template", t_tpl_ours, t_tpl_plain, f"{cells} cuts, chunk {chunk}, 8 arrays"),
        (f"sweep: {n_blocks} blocks written", t_blk_ours, t_blk_plain,
         f"overhead {per_block * 1e3:+.2f} ms per block"),
        ("  per block", t_blk_ours / n_blocks, t_blk_plain / n_blocks, ""),
        ("sweep: resume check (state)", t_state, t_read_plain, f"vs plain open + load; "
                                                                f"{t_state / n_blocks * 1e3:.2f} ms per block"),
        ("sweep: finish", t_finish, t_consolidate, "vs plain consolidate_metadata"),
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--dir", default=None, help="where to write the stores (default: a temporary directory)")
    args = ap.parse_args(argv)
    base = Path(tempfile.mkdtemp(prefix="bench-integrity-", dir=args.dir))
    try:
        rows = bench_cache(base, args.repeat) + bench_sweep(base, args.repeat)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    import zarr

    print(f"store integrity cost: {cores()}; median of {args.repeat} runs; zarr {zarr.__version__}, "
          f"xarray {xr.__version__}; stores under {base.parent}")
    head = f"{'operation':<36} {'checked (ms)':>13} {'plain (ms)':>11} {'ratio':>7}  note"
    print(head)
    print("-" * len(head))
    for name, ours, plain, note in rows:
        p = f"{plain * 1e3:11.1f}" if plain is not None else f"{'':>11}"
        r = f"{ours / plain:7.2f}" if plain else f"{'':>7}"
        print(f"{name:<36} {ours * 1e3:13.1f} {p} {r}  {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
