"""Runs that cannot write, or are stopped before they start: a clear refusal
or message, never a traceback.

- A store root on a read-only file system (or a folder this user may not
  write) is refused before any work, naming ``store.root``; the run had
  failed at the catalogue's lock with a traceback.
- What the file system refuses during a run (a file where a folder of the
  store goes, a folder made read-only, a full disk) ends in ``error:`` naming
  the path, exit 2.
- Ctrl-C before the run starts (while Hydra composes the configuration)
  ends in one line, exit 130.
"""
import os
import subprocess
import sys

import pytest

from pipeline.config import ConfigError
from pipeline.run import run

from .conftest import REPO, SMALL, make_cfg


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def test_a_store_root_on_a_read_only_file_system_is_refused_before_any_work(tmp_path, monkeypatch):
    root = tmp_path / "data"
    real = os.statvfs

    class ReadOnly:  # what statvfs says of a read-only mount (a real one needs privileges to make)
        def __init__(self, res):
            self.f_flag = res.f_flag | os.ST_RDONLY

    monkeypatch.setattr(os, "statvfs", lambda p: ReadOnly(real(p)))
    for where in (root, root / "below" / "it"):  # the root, or the folder it would be made in
        with pytest.raises(ConfigError, match=rf"store.root={where}: {tmp_path} is on a read-only file system"):
            run(make_cfg(f"store.root={where}", *SMALL, "stage=slop"), echo=lambda *_: None)
    assert list(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into a folder of mode 0555")
def test_a_store_root_this_user_may_not_write_is_refused_on_the_command_line(tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    root.chmod(0o555)
    try:
        proc = cli(f"store.root={root}", *SMALL, "stage=slop")
    finally:
        root.chmod(0o755)
    assert proc.returncode == 2, proc.stderr
    assert f"error: store.root={root}: {root} is not writable by this user" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_what_the_file_system_refuses_during_a_run_is_said_without_a_traceback(tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    (root / "cache").write_text("not a folder\n")  # where the shared caches go
    proc = cli(f"store.root={root}", *SMALL, "stage=slop")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert f"error: [Errno 20] Not a directory: '{root / 'cache' / 'linearization'}'" in proc.stderr, proc.stderr
    listed = cli("list", f"store.root={root}")
    assert "0 experiments" in listed.stdout, listed.stdout  # the experiment it made was taken back


def test_ctrl_c_before_the_run_starts_says_so_in_one_line():
    proc = subprocess.run([sys.executable, "-c", "from pipeline.__main__ import _leave\n"
                                                 "def run():\n    raise KeyboardInterrupt\n_leave(run)"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 130
    assert proc.stderr == "interrupted before anything was computed\n", proc.stderr


def test_gc_on_a_store_it_cannot_write_says_so_without_a_traceback(tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    (root / "catalog.json.lock").mkdir()  # what a lock cannot be opened as (as a read-only root refuses it)
    proc = cli("gc", f"store.root={root}", "--remove", "0123456789ab")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("error: [Errno 21] Is a directory"), proc.stderr


def test_a_run_ends_without_zarrs_exit_handler_failing_on_a_busy_machine():
    """zarr's exit handler waits 0.2 s for its IO loop's thread and then closes the loop regardless: on a
    machine busy with two runs at once that raised "Cannot close a running event loop", printed as a
    traceback after a run's last line (tests/test_concurrency.py's two feeds at once failed on it)."""
    proc = subprocess.run([sys.executable, "-c", (
        "import time\nfrom pipeline.__main__ import _leave\n"
        "def run():\n"
        "    from zarr.core.sync import _get_loop\n"
        "    _get_loop().call_soon_threadsafe(time.sleep, 2)  # its loop thread still busy at the exit\n"
        "    time.sleep(0.05)\n"
        "    print('done', flush=True)\n"
        "_leave(run)")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout == "done\n"
    assert proc.stderr == "", proc.stderr


def test_ctrl_c_while_the_command_line_imports_says_so_in_one_line():
    """SIGINT during the command line's imports (its first second) gave a traceback through the import
    machinery; a delay inserted into the import of hydra stands in for a slow one."""
    import signal
    import time

    code = ("import sys, time, runpy, builtins\n"
            "real = builtins.__import__\n"
            "def slow(name, *a, **k):\n"
            "    if name == 'hydra':\n"
            "        print('importing', flush=True); time.sleep(30)\n"
            "    return real(name, *a, **k)\n"
            "builtins.__import__ = slow\n"
            "sys.argv = ['pipeline', '--help']\n"
            "runpy.run_module('pipeline', run_name='__main__', alter_sys=True)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "importing"
    time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err == "interrupted before anything was computed\n", err
