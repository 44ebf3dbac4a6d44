"""Command line.

    python -m pipeline [key=value ...]        run (Hydra; -m for a multirun over any keys)
    python -m pipeline list [--root R]        the experiments of the store, with their numbers and size
    python -m pipeline gc [--root R] [--remove ID ...] [--older-than DAYS] [--dry-run]
    python -m pipeline check [ROOT]           check a store root against the dataset contract
    python -m pipeline dvc                    print dvc.yaml as derived from the stage declarations

Kept free of side effects at import time beyond registering the schema:
dask worker processes re-import ``__main__``.
"""
from __future__ import annotations

import argparse
import sys

#: what a Ctrl-C says before a run has started (imports, Hydra composing)
EARLY_INTERRUPT = "interrupted before anything was computed"


def _interrupted_at_start(signum, frame) -> None:
    """Ctrl-C while this module imports (hydra, omegaconf, the configuration:
    about a second): the line a run's early Ctrl-C gives, not a traceback
    through the import machinery."""
    import os

    print(EARLY_INTERRUPT, file=sys.stderr)
    os._exit(130)


if __name__ == "__main__":  # the command line only: dask's worker processes import this module too
    import signal

    signal.signal(signal.SIGINT, _interrupted_at_start)

import hydra
from omegaconf import DictConfig
from omegaconf.errors import MissingMandatoryValue

from pipeline.config import ConfigError, register

register()


def _exit_error(exc) -> None:
    print(f"error: {exc}", file=sys.stderr)
    sys.exit(2)


@hydra.main(config_path="../conf", config_name="config", version_base=None)
def hydra_main(cfg: DictConfig) -> str:
    """One run; returns its closing line (a multirun prints every job's at the end,
    ``pipeline.run.MultirunSummary``). In a multirun a job's error is printed and
    the other jobs go on."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from pipeline.experiment_store import overrides_keep_identity
    from pipeline.run import run
    from pipeline.store import DamagedStore, StoreBusy

    lines = []
    try:
        run(cfg, echo=lambda line: (print(line, flush=True), lines.append(line)),
            own_defaults=overrides_keep_identity(HydraConfig.get()))
    except (ConfigError, OSError, MissingMandatoryValue, DamagedStore, StoreBusy) as exc:
        # OSError: FileNotFoundError, and what the store root's file system refuses (a folder made read-only or
        # another user's, a full disk, a file where a folder goes): said, naming the path, not a traceback
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            print(f"error: {exc}", file=sys.stderr)
            return f"FAILED: {exc}"
        _exit_error(exc)
    except KeyboardInterrupt as exc:
        print(str(exc) or "interrupted: finished work is kept; rerun the same command to go on", file=sys.stderr)
        sys.exit(130)
    return closing_line(lines)


def closing_line(lines: list[str]) -> str:
    """A job's closing line for the multirun's list: its summary and its done
    line, as ``SLOP vs time domain ... 5.1 Hz; all in 8.67 s (experiment ...)``
    (joined by a space they read ``5.1 Hz all in 8.67 s``)."""
    done = [line for line in lines if line.startswith(("[   summary]", "[      done]"))]
    return "; ".join(line.split("]", 1)[1].strip() for line in done)


def _store_root_key(argv, *, positional=False) -> list:
    """The subcommands' arguments with ``store.root=X``, the key a run takes,
    as ``--root X`` (``positional``: as ``X``, for ``check``); a user writes
    both, and ``check store.root=X`` read the whole argument as a path."""
    out = []
    for a in argv:
        if a.startswith("store.root="):
            out += [a.split("=", 1)[1]] if positional else ["--root", a.split("=", 1)[1]]
        else:
            out.append(a)
    return out


def cmd_list(argv) -> int:
    from pipeline.experiment_store import table

    ap = argparse.ArgumentParser(prog="python -m pipeline list", description="the experiments of the store")
    ap.add_argument("--root", default=None, help="store root (default: $SLOP_STORE or the project's data/); "
                                                 "store.root=X also works")
    args = ap.parse_args(_store_root_key(argv))
    df = table(args.root)
    print(f"store {df.attrs['root']}: {df['experiment'].nunique() if len(df) else 0} experiments, "
          f"{df.attrs['total_bytes'] / 1e6:.1f} MB" + (" (catalogue rebuilt from the stores)" if df.attrs["rebuilt"]
                                                      else ""))
    for folder, problem in df.attrs["damaged"].items():  # left out of the table: neither opened nor written to
        print(f"not listed: {folder}: {problem}")
    if len(df):
        cols = ["experiment", "feed", "differs", "complete", "incomplete", "unstable_share", "min_b_crit_mm",
                "agreement", "size_mb", "path"]
        with __import__("pandas").option_context("display.width", 200, "display.max_colwidth", 60):
            print(df[cols].to_string(index=False, float_format=lambda x: f"{x:.4g}"))
        if (df["incomplete"] != "").any():
            print("incomplete: a stage not finished (its run was interrupted, or is running now); "
                  "the same command resumes it")
    return 0


def cmd_gc(argv) -> int:
    from pipeline.experiment_store import find_root, gc, sweep_leftovers

    ap = argparse.ArgumentParser(prog="python -m pipeline gc",
                                 description="remove experiments (never one being written)")
    ap.add_argument("--root", default=None)
    ap.add_argument("--remove", nargs="*", default=[],
                    help="experiment ids or folders (names, or paths as `list` prints them); a record `list` "
                         "does not list (damaged) by its folder only")
    ap.add_argument("--older-than", type=float, default=None, metavar="DAYS",
                    help="remove experiments not updated for DAYS days (never a damaged record: its dates "
                         "cannot be trusted)")
    ap.add_argument("--dry-run", action="store_true")
    args = ap.parse_args(_store_root_key(argv))
    if not args.remove and args.older_than is None:
        cmd_list(["--root", args.root] if args.root else [])
        sweep_leftovers(args.root, dry_run=args.dry_run)  # garbage whatever is named
        print("name experiments with --remove ID ... or an age with --older-than DAYS")
        return 0
    missed = []
    removed = gc(args.root, remove=args.remove, older_than_days=args.older_than, dry_run=args.dry_run,
                 missed=missed)
    root = find_root(args.root)
    if removed and not args.dry_run and (root / "index.html").is_file():  # else it links what is gone until a run
        from pipeline.report import write_index  # here, not in gc: stages import the experiment store (dvc deps)

        write_index(root)
    if missed:  # a script must not take a removal that did not happen for done
        print(f"not removed: {', '.join(missed)} (see above)", file=sys.stderr)
        return 1
    return 0


def cmd_check(argv) -> int:
    from pipeline.contract import main as contract_main

    return contract_main(_store_root_key(argv, positional=True))


def cmd_dvc(argv) -> int:
    from pipeline.dvc import render

    print(render(), end="")
    return 0


SUBCOMMANDS = {"list": cmd_list, "gc": cmd_gc, "check": cmd_check, "dvc": cmd_dvc}


def main() -> None:
    argv = sys.argv[1:]
    if argv and argv[0] in SUBCOMMANDS:
        try:
            sys.exit(SUBCOMMANDS[argv[0]](argv[1:]))
        except BrokenPipeError:  # `python -m pipeline list | head`: the reader has what it wanted
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            sys.exit(0)
        except (ConfigError, OSError, ValueError) as exc:  # OSError: a gc on a read-only store root, say
            _exit_error(exc)
    from pipeline.config import (unknown_group_options, unknown_override_keys, unreadable_group_files,
                                 wrong_override_types)

    overrides = [a for a in argv if not a.startswith("-")]
    bad = unknown_override_keys(overrides)
    if bad:
        key, hint = bad[0]
        _exit_error(ConfigError(f"{key}: not a configuration key" + (f"; {hint}" if hint else "")
                                + " (README: command-line keys; `+key=value` cannot add keys either)"))
    # a group option that is not there (joint=hertzz): unless another search path may hold it
    elsewhere = any("searchpath" in a or a.startswith(("-c", "--config")) for a in argv)
    wrong = (wrong_override_types(overrides) or (unknown_group_options(overrides) if not elsewhere else [])
             or unreadable_group_files(overrides))
    if wrong:  # before Hydra, whose refusal exits 1; every value of a multirun, before any job runs
        _exit_error(ConfigError(wrong[0]))
    _mode_from_the_command_line(argv)
    hydra_main()


def _mode_from_the_command_line(argv) -> None:
    """Before a run Hydra composes the whole configuration once more, only to
    read ``hydra.mode`` from it (``Hydra.get_mode``; 0.1-0.3 s). conf/ leaves
    it null (tests/test_config.py checks), and then Hydra takes the mode from
    the command line (``-m`` or not). When no argument names a ``hydra`` key
    or group, or another config (``-cn``, ``-cp``, ``-cd``), nothing else can
    set it either, so that composition is skipped: ``get_mode`` answers None,
    what it would have found, without composing. Any other command line
    keeps Hydra's own (restored, for a second command line in one process)."""
    from hydra._internal.hydra import Hydra

    own = _HYDRA_GET_MODE.setdefault("own", getattr(Hydra, "get_mode", None))
    if not callable(own):
        return
    skip = not any(a.lstrip("+~").startswith("hydra") or a.startswith(("-c", "--config")) for a in argv)
    Hydra.get_mode = (lambda self, config_name, overrides: None) if skip else own


_HYDRA_GET_MODE: dict = {}  # Hydra's own get_mode, kept by _mode_from_the_command_line


def _leave(run) -> None:
    """Run ``run()`` and end the process with its exit status, without Python's
    teardown of the modules, which only frees memory the system frees anyway:
    0.25-0.3 s of a 3 s sweep process (0.08 s after importing zarr alone,
    0.16 s after distributed; docs/speed.md). What a normal exit does that
    matters is done first: the atexit handlers (logging's flush and close of
    its files among them) and the flush of stdout and stderr. A run that
    leaves a thread other than daemons running, or ends with an exception
    other than ``SystemExit``, exits the usual way (tests/test_config.py)."""
    import atexit
    import os
    import threading

    try:
        run()
        code = 0
    except SystemExit as exc:
        code = exc.code
    except KeyboardInterrupt:  # Ctrl-C before a run started (Hydra composing): what a run's Ctrl-C says
        print(EARLY_INTERRUPT, file=sys.stderr)
        code = 130
    if code is not None and not isinstance(code, int):  # SystemExit("message"): printed, status 1
        print(code, file=sys.stderr)
        code = 1
    if any(t is not threading.main_thread() and t.is_alive() and not t.daemon for t in threading.enumerate()):
        sys.exit(code)
    zarr_sync = sys.modules.get("zarr.core.sync")
    if zarr_sync is not None and hasattr(zarr_sync, "cleanup_resources"):
        # zarr's handler stops its IO loop's daemon thread, which os._exit ends anyway; it waits 0.2 s for it,
        # then closes the loop regardless, and on a busy machine (two runs at once) that raised "Cannot close
        # a running event loop", printed as a traceback after the run's last line. Every write is synchronous:
        # nothing of zarr's is pending by now
        atexit.unregister(zarr_sync.cleanup_resources)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can reach the reader
            pass
    os._exit(code or 0)


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)  # from here on a run's Ctrl-C (_leave, run)
    _leave(main)
