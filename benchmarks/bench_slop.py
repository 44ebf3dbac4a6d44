"""SLOP speed on the paper's grid (251 speeds x 91 chip widths), printed as a table.

    python benchmarks/bench_slop.py

Rows: in-process cold (empty store: linearize + lobes + slop for feed 0.04), in-process warm
(new feeds whose loads the cache already holds: the median of WARM_FEEDS, each a whole `run`
with its checks, records, report and index), in-process extension (feed 0.16: only the loads
above the cached 350 N are new), and whole `python -m pipeline stage=slop` processes
(start-up, imports and zarr writes included), cold and warm. The paper: 5857 s.

Then the store write of one SLOP map, in the same run: `store.encode` (xarray's encoding,
zarr's arrays created and written concurrently) against xarray's own `to_zarr` of the same
dataset into memory (the same bytes; the ratio is what a new feed gained).
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def compose(root, *overrides):
    from hydra import compose as hcompose, initialize_config_dir
    from pipeline.config import register

    register()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base=None):
        return hcompose(config_name="config", overrides=[f"store.root={root}", "stage=slop", *overrides])


def in_process(root, feed):
    from pipeline.run import run

    cfg = compose(root, f"feed={feed}")  # configuration set-up: not part of the timing
    t0 = time.perf_counter()
    res = run(cfg, echo=lambda *_: None)
    wall = time.perf_counter() - t0
    return wall, res["linearize"].numbers["computed"], res["linearize"].numbers["reused"]


def synthesis_only(root, feed, repeat=20):
    """SLOP map of a feed from the loaded surface: the computation without any zarr I/O."""
    from pipeline.config import grid_values
    from pipeline.model import feed as feed_m
    from pipeline.run import context
    from pipeline.surface import cached, slop_map

    cfg = compose(root, f"feed={feed}")
    ctx = context(cfg, echo=lambda *_: None)
    lob = cached(ctx, "lobes")
    chip = grid_values(cfg.grid.chip_width)
    t0 = time.perf_counter()
    for _ in range(repeat):
        slop_map(ctx.model, lob, feed_m(cfg), chip, 0.0)
    return (time.perf_counter() - t0) / repeat


#: new feeds below 0.04 mm/rev: their loads are all in the cache the 0.04 run made
WARM_FEEDS = (0.02, 0.015, 0.025, 0.03, 0.035, 0.012, 0.018)


def encode_ratio(root, repeat=20):
    """(store.encode s, xarray to_zarr s) of the SLOP map of feed 0.02, medians."""
    import statistics

    import xarray as xr
    from zarr.storage import MemoryStore

    from pipeline.store import checksummed_encoding, encode

    ds = xr.open_zarr(next(Path(root).rglob("feed-0.02/slop.zarr"))).load()
    for var in ds.variables.values():
        var.encoding = {}

    def by_xarray():
        ds.to_zarr(MemoryStore({}), mode="w", zarr_format=3, consolidated=True, encoding=checksummed_encoding(ds))

    out = []
    for f in (lambda: encode(ds), by_xarray):
        f()
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            f()
            times.append(time.perf_counter() - t0)
        out.append(statistics.median(times))
    return out


def whole_process(root, feed):
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pipeline", f"store.root={root}", "stage=slop", f"feed={feed}"],
                   cwd=REPO, check=True, capture_output=True)
    return time.perf_counter() - t0


def main():
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        # compile/load the numba kernels once, outside the timings (they are cached on disk)
        in_process(Path(tmp) / "warmup", 0.02)
        root = Path(tmp) / "a"
        wall, computed, reused = in_process(root, 0.04)
        rows.append(("in-process, cold cache", 0.04, computed, reused, wall))
        warm = [in_process(root, feed) for feed in WARM_FEEDS]
        walls = sorted(w for w, _, _ in warm)
        rows.append((f"in-process, warm, median of {len(warm)}", 0.02, warm[0][1], warm[0][2],
                     walls[len(walls) // 2]))
        wall, computed, reused = in_process(root, 0.16)
        rows.append(("in-process, extend cache", 0.16, computed, reused, wall))
        rows.append(("synthesis only, no I/O", 0.08, 0, 2801, synthesis_only(root, 0.08)))
        fast, slow = encode_ratio(root)
        root = Path(tmp) / "b"
        rows.append(("whole process, cold cache", 0.04, "", "", whole_process(root, 0.04)))
        rows.append(("whole process, warm cache", 0.02, "", "", whole_process(root, 0.02)))
    cuts = 251 * 91
    print(f"SLOP on the paper grid: 251 speeds x 91 chip widths = {cuts} cuts; {os.cpu_count()} cores")
    print(f"{'run':<28} {'feed mm/rev':>11} {'loads new':>10} {'reused':>7} {'wall s':>8} {'cuts/s':>10} {'vs paper 5857 s':>16}")
    for label, feed, computed, reused, wall in rows:
        print(f"{label:<28} {feed:>11g} {computed!s:>10} {reused!s:>7} {wall:>8.3f} {cuts / wall:>10.0f} {5857 / wall:>15.0f}x")
    print(f"warm new feeds, each s: {', '.join(f'{w:.3f}' for w in walls)} (feeds {', '.join(map(str, WARM_FEEDS))} "
          "mm/rev)")
    print(f"writing one SLOP map (8 arrays) in memory: store.encode {fast * 1e3:.1f} ms, xarray to_zarr "
          f"{slow * 1e3:.1f} ms: {slow / fast:.2f}x")


if __name__ == "__main__":
    main()
