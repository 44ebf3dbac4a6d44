"""Cost of a sweep's block writes on the client, printed as a table.

    python benchmarks/bench_writes.py [--repeat 9]

The paper grid's time-domain store (91 x 101 cuts, blocks of 16 x 16: 42
blocks, 7 variables and ``done``): its template, then every block written
with random values, by ``regions.RegionWriter`` (zarr encodes a block's
chunks into memory, the pipeline writes the files, ``done`` last) and, in
the same run, by zarr writing into the store itself (every variable at
once, then ``done``: what the writer did before). Wall time and the
process's CPU time (zarr's threads included) of the 42 writes, best of
``--repeat`` fresh stores; the files of the two are compared byte for byte.
The client's CPU is what takes turns with the kernel threads during a sweep.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import regions, sweep  # noqa: E402
from pipeline.timedomain import VARIABLES  # noqa: E402

CHIP = np.round(0.5 + 0.05 * np.arange(91), 10)
SPEED = np.round(3000.0 + 30.0 * np.arange(101), 10)


class ZarrWriter:
    """The second implementation: zarr writes the block into the store's arrays itself."""

    def __init__(self, path: Path, variables):
        import zarr

        group = zarr.open_group(str(path), mode="r+", zarr_format=3)
        self.names = list(variables)
        self.arrays = {name: group[name].with_config({"write_empty_chunks": True}) for name in (*self.names, "done")}

    def write(self, res: dict, region) -> None:
        from zarr.core.sync import sync

        lead = tuple(s.stop - s.start for s in region)

        async def data_then_done():
            await asyncio.gather(*(self.arrays[n].async_array.setitem(region, res[n]) for n in self.names))
            await self.arrays["done"].async_array.setitem(region, np.ones(lead, dtype=bool))

        sync(data_then_done())


def results(seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for rows, cols in sweep.blocks(CHIP.size, SPEED.size, 16):
        shape = (rows.stop - rows.start, cols.stop - cols.start)
        out.append(((rows, cols), {name: rng.random(shape) if dtype == "f8" else rng.random(shape) > 0.5
                                   for name, (dtype, *_) in VARIABLES.items()}))
    return out


def timed_writes(writer_cls, template: Path, path: Path, blocks, repeat: int) -> tuple[float, float]:
    best_wall, best_cpu = float("inf"), float("inf")
    for _ in range(repeat):
        shutil.rmtree(path, ignore_errors=True)
        shutil.copytree(template, path)
        writer = writer_cls(path, list(VARIABLES))
        c0, t0 = time.process_time(), time.perf_counter()
        for region, res in blocks:
            writer.write(res, region)
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best_wall, best_cpu


def files(path: Path) -> dict:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in path.rglob("*") if p.is_file()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=9, help="fresh stores per writer (best time)")
    args = ap.parse_args(argv)
    blocks = results()
    with tempfile.TemporaryDirectory() as tmp:
        template = Path(tmp) / "template.zarr"
        sweep.write_template(sweep.template(VARIABLES, CHIP, SPEED), template, 16)
        ours = timed_writes(regions.RegionWriter, template, Path(tmp) / "ours.zarr", blocks, args.repeat)
        theirs = timed_writes(ZarrWriter, template, Path(tmp) / "zarr.zarr", blocks, args.repeat)
        same = files(Path(tmp) / "ours.zarr") == files(Path(tmp) / "zarr.zarr")
    print(f"{len(blocks)} block writes of the paper grid's time-domain store (16 x 16 cuts, {len(VARIABLES)} "
          f"variables + done), best of {args.repeat}; os.cpu_count() = {os.cpu_count()}")
    head = f"{'writer':<52} {'wall s':>7} {'CPU s':>7} {'CPU ms/block':>13}"
    print(head)
    print("-" * len(head))
    for name, (wall, cpu) in (("RegionWriter (zarr encodes in memory, files here)", ours),
                              ("zarr writes into the store (before)", theirs)):
        print(f"{name:<52} {wall:>7.3f} {cpu:>7.3f} {cpu / len(blocks) * 1e3:>13.2f}")
    print(f"CPU ratio zarr / RegionWriter: {theirs[1] / ours[1]:.2f}x; the files are byte for byte the same: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
