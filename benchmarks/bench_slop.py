"""SLOP speed on the paper's grid (251 speeds x 91 chip widths), printed as a table.

    python benchmarks/bench_slop.py

Rows: in-process cold (empty store: linearize + lobes + slop for feed 0.04), in-process warm
(a second feed, 0.02, whose loads the cache already holds), in-process extension (feed 0.16:
only the loads above the cached 350 N are new), and whole `python -m pipeline stage=slop`
processes (start-up, imports and zarr writes included), cold and warm. The paper: 5857 s.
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
        for label, feed in [("in-process, cold cache", 0.04), ("in-process, warm cache", 0.02),
                            ("in-process, extend cache", 0.16)]:
            wall, computed, reused = in_process(root, feed)
            rows.append((label, feed, computed, reused, wall))
        rows.append(("synthesis only, no I/O", 0.08, 0, 2801, synthesis_only(root, 0.08)))
        root = Path(tmp) / "b"
        rows.append(("whole process, cold cache", 0.04, "", "", whole_process(root, 0.04)))
        rows.append(("whole process, warm cache", 0.02, "", "", whole_process(root, 0.02)))
    cuts = 251 * 91
    print(f"SLOP on the paper grid: 251 speeds x 91 chip widths = {cuts} cuts; {os.cpu_count()} cores")
    print(f"{'run':<28} {'feed mm/rev':>11} {'loads new':>10} {'reused':>7} {'wall s':>8} {'cuts/s':>10} {'vs paper 5857 s':>16}")
    for label, feed, computed, reused, wall in rows:
        print(f"{label:<28} {feed:>11g} {computed!s:>10} {reused!s:>7} {wall:>8.3f} {cuts / wall:>10.0f} {5857 / wall:>15.0f}x")


if __name__ == "__main__":
    main()
