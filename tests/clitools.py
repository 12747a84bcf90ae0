"""How the tests run the installed console scripts (used by several test modules and conftest)."""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import forkserver
from kdp_lerobot.env.registration import MAX_STEPS_VAR

BIN = Path(sys.executable).parent  # the venv's bin/: what a user runs
#: Console scripts that run in the fork server (tests/forkserver.py), by name prefix.
FORKED_SCRIPTS = ("kdp-", "lerobot-train", "lerobot-eval")
_server: dict = {}  # this process's fork server: "process", "socket", "shims" (started on first use)


def cli_environment(**extra: str) -> dict[str, str]:
    """The environment for subprocess runs of the CLIs: offline, one thread (on small shared CI
    machines torch's default of a thread per core makes the tiny per-decision matmuls spin against
    whatever else runs there), and no display help (the env's renderer must be silent by itself)."""
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", HF_HUB_OFFLINE="1", WANDB_MODE="disabled",
               MPLBACKEND="Agg")
    env.pop("SDL_VIDEODRIVER", None)
    env.update(extra)
    return env


def fork_server_socket() -> str | None:
    """The socket of this process's fork server (tests/forkserver.py), started on first use and
    stopped when the process exits; None where ``KDP_TEST_NO_FORKSERVER=1`` asks for plain
    processes. Under pytest-xdist each worker has its own."""
    if os.environ.get("KDP_TEST_NO_FORKSERVER") == "1":
        return None
    if not _server:
        # A short path: Unix socket paths are limited to about 100 characters.
        folder = Path(tempfile.mkdtemp(prefix="kdpfs"))
        env = cli_environment()
        env.pop(MAX_STEPS_VAR, None)  # set per run, read by kdp_lerobot in each child
        process = subprocess.Popen([sys.executable, str(Path(forkserver.__file__)), str(folder / "s")], env=env,
                                   stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
        if process.stdout.readline().strip() != "ready":
            process.kill()
            raise RuntimeError("the test fork server (tests/forkserver.py) did not start")
        (folder / "bin").mkdir()
        _server.update(process=process, socket=str(folder / "s"), shims=folder / "bin")
        atexit.register(_stop_server, folder)
    return _server["socket"]


def _stop_server(folder: Path) -> None:
    _server["process"].kill()
    _server["process"].wait()
    shutil.rmtree(folder, ignore_errors=True)


def console_script(name: str) -> Path:
    """Path of an installed console script of this venv, or of its fork-server shim for the
    :data:`FORKED_SCRIPTS` (same arguments, streams, exit codes and signals; tests/forkserver.py)."""
    exe = BIN / name
    assert exe.exists(), f"console script {exe} is not installed in this venv"
    if not name.startswith(FORKED_SCRIPTS) or fork_server_socket() is None:
        return exe
    shim = _server["shims"] / name
    if not shim.exists():
        forkserver.write_shim(shim, name, _server["socket"])
    return shim
