"""Hashes of every stored value under a store root, to prove that a change of
the code left the results bit-identical.

    python benchmarks/store_hashes.py ROOT [--out FILE]          # print / write the hashes
    python benchmarks/store_hashes.py ROOT --check FILE          # compare with a recorded file
    python benchmarks/store_hashes.py --run --check benchmarks/baseline_full_hashes.json
        # run the default pipeline and feed=0.16 into a temporary root and compare with the hashes
        # recorded by the code before the restructuring (git 7b55618^: stores at the root, caches as
        # linearization.zarr / lobes.zarr); cut_load is expected to differ in its last bit (SI), and
        # impact.zarr:peak_frequency since 2026-12-21 (read between the bins, impact format 3), and
        # lobes.zarr:b_lim, chatter_frequency, lobe_number since the lobe edges at a sign change of
        # Re G are kept (879 of 175951 points, 8-13 mm before; the slop maps are unchanged)

Bit for bit means the same BLAS kernels as the recorded run: numpy's OpenBLAS picks
them by CPU (SkylakeX on the AMD Zen 4 that recorded baseline_full_hashes.json, Haswell
on a Zen 5), and they round differently (the static equilibria by up to 4e-14 relative),
so on another CPU run it with ``OPENBLAS_CORETYPE=SkylakeX`` (an AVX-512 machine).

Every zarr store under ROOT is opened with xarray; every variable (data and
coordinates) is hashed from its values (dtype, shape and bytes; NaNs made
canonical, so a NaN fill value and a computed NaN hash alike). Attributes are
not hashed (they carry dates, versions and keys that a refactor may change).
The key of a store is its path relative to ROOT.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np


def array_hash(values) -> str:
    a = np.asarray(values)
    if a.dtype.kind == "f":
        a = np.where(np.isnan(a), np.nan, a).astype(a.dtype)  # one NaN bit pattern
        a = np.where(a == 0, 0.0, a).astype(a.dtype)          # -0.0 and 0.0 alike
    elif a.dtype.kind in "OUS":
        a = np.asarray([str(x) for x in a.ravel()])
        return hashlib.sha256(("|".join(a.tolist()) + str(a.shape)).encode()).hexdigest()[:20]
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:20]


def store_values(root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """{store path relative to ROOT: {variable: its values}} of every zarr store under ROOT (text
    variables as arrays of str)."""
    import xarray as xr

    root = Path(root)
    out = {}
    for path in sorted(root.rglob("*.zarr")):
        if not (path / "zarr.json").is_file() or ".tmp-" in path.name or ".old-" in path.name:
            continue
        ds = xr.open_zarr(path, consolidated=None, chunks=None).load()
        out[path.relative_to(root).as_posix()] = {
            name: (np.asarray([str(x) for x in ds[name].values.ravel()]).reshape(ds[name].shape)
                   if ds[name].dtype.kind == "O" else np.asarray(ds[name].values)) for name in sorted(ds.variables)}
    return out


def store_hashes(root: str | Path) -> dict[str, dict[str, str]]:
    return {store: {name: array_hash(v) for name, v in variables.items()}
            for store, variables in store_values(root).items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", nargs="?")
    ap.add_argument("--out")
    ap.add_argument("--check")
    ap.add_argument("--run", action="store_true", help="run the default pipeline and feed=0.16 first")
    args = ap.parse_args(argv)
    if args.run:
        import subprocess
        import tempfile

        args.root = args.root or tempfile.mkdtemp(prefix="slop-identity-")
        for feed in ("0.04", "0.16"):
            subprocess.run([sys.executable, "-m", "pipeline", f"store.root={args.root}", f"feed={feed}"],
                           cwd=Path(__file__).resolve().parents[1], check=True, capture_output=True)
    got = store_hashes(args.root)
    for old, prefix in (("linearization.zarr", "cache/linearization/"), ("lobes.zarr", "cache/lobes/")):
        caches = [k for k in got if k.startswith(prefix)]
        if len(caches) == 1:  # the layout of the experiment store: one cache of each kind here
            got[old] = got[caches[0]]
    if args.out:
        Path(args.out).write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    if args.check:
        want = json.loads(Path(args.check).read_text())
        bad = []
        for store, variables in want.items():
            for name, h in variables.items():
                if got.get(store, {}).get(name) != h:
                    bad.append(f"{store}:{name}")
        print(f"{sum(len(v) for v in want.values())} values compared, {len(bad)} differ"
              + (": " + ", ".join(bad) if bad else ""))
        return 1 if bad else 0
    if not args.out:
        print(json.dumps(got, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
