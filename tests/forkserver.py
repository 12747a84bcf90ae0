"""A fork server for the documented commands: import the heavy libraries once, fork per run.

About 200 documented commands run in the suite, each a fresh ``.venv/bin/kdp-*`` or ``lerobot-*``
process, and each of those spends about 10 CPU-seconds importing torch, LeRobot, diffusers and
highway-env before it does its few shrunk steps. This server imports them once; a run is then a
``fork()`` of it that becomes the console script: the child takes the caller's stdin/stdout/stderr
(passed over a Unix socket), working directory, environment and argv, and calls the script's entry
point exactly as the installed wrapper does (``sys.exit(main())``), so argparse, exit codes,
tracebacks and atexit handlers are the script's own (:func:`run_as_script`). Only third-party libraries are
preloaded: ``kdp_lerobot`` reads ``KDP_MAX_EPISODE_STEPS`` when it registers the envs, so it is
imported fresh in every child, with that child's environment.

The caller is a shim with the console script's name (:func:`write_shim`), so shell commands, loops
included, run unchanged: ``.venv/bin/kdp-train ...`` in a test workspace is the shim.

    python forkserver.py SOCKET   # prints "ready" once it accepts runs
"""

from __future__ import annotations

import atexit
import gc
import importlib
import json
import os
import select
import socket
import struct
import sys
import threading
import warnings
from pathlib import Path

#: What the children would otherwise import one by one (none reads the per-command environment
#: at import time beyond what every command shares: offline hub, Agg backend, one OpenMP thread).
PRELOAD = ("torch", "torchvision", "numpy", "gymnasium", "highway_env", "matplotlib.pyplot",
           "diffusers.schedulers", "lerobot.policies.factory", "lerobot.datasets.lerobot_dataset",
           "lerobot.scripts.lerobot_train", "lerobot.scripts.lerobot_eval")
_HEADER = struct.Struct("!I")
_STATUS = struct.Struct("!i")


def _recv_exactly(conn: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = conn.recv(n - len(data))
        if not chunk:
            raise ConnectionError("the shim closed the connection mid-request")
        data += chunk
    return data


def _become(conn: socket.socket):
    """In the forked child: take over the caller's fds, cwd, environment and argv, and return the
    console script's entry point."""
    from importlib.metadata import entry_points

    header, fds, _, _ = socket.recv_fds(conn, _HEADER.size, 3)
    request = json.loads(_recv_exactly(conn, _HEADER.unpack(header)[0]))
    conn.close()
    for target, fd in enumerate(fds):
        os.dup2(fd, target)
        os.close(fd)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    sys.argv = request["argv"]
    sys.path[0] = os.path.dirname(sys.executable)  # where the installed wrapper would put it
    (ep,) = entry_points(group="console_scripts", name=request["script"])
    return ep.load()


def serve(path: str):
    """Accept runs until killed. Returns (in a forked child only) the entry point to call."""
    for name in PRELOAD:
        importlib.import_module(name)
    gc.freeze()  # the children's collections then leave the preloaded objects (and their pages) alone
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(path)
    server.listen(16)
    print("ready", flush=True)
    running: dict[int, socket.socket] = {}  # child pid -> the shim waiting for its exit status
    while True:
        ready, _, _ = select.select([server], [], [], 0.05)
        if ready:
            conn, _ = server.accept()
            with warnings.catch_warnings():
                # pyarrow's jemalloc keeps a background thread; jemalloc is fork-safe (it
                # re-creates the thread in the child), and a fresh script process has it too.
                warnings.filterwarnings("ignore", "This process .* is multi-threaded", DeprecationWarning)
                pid = os.fork()
            if pid == 0:
                server.close()
                for other in running.values():
                    other.close()
                return _become(conn)
            running[pid] = conn
        while running:
            pid, status = os.waitpid(-1, os.WNOHANG)
            if pid == 0:
                break
            conn = running.pop(pid)
            try:
                conn.sendall(_STATUS.pack(os.waitstatus_to_exitcode(status)))
            except OSError:
                pass  # the shim is gone (killed by a timeout): nobody to tell
            conn.close()


SHIM = '''#!{python} -IS
# A console script run by the test fork server (tests/forkserver.py).
import json, os, socket, struct, sys
conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
conn.connect({socket_path!r})
request = json.dumps({{"script": {script!r}, "argv": sys.argv, "cwd": os.getcwd(), "env": dict(os.environ)}}).encode()
socket.send_fds(conn, [struct.pack("!I", len(request))], [0, 1, 2])
conn.sendall(request)
status = b""
while len(status) < 4:
    chunk = conn.recv(4 - len(status))
    if not chunk:
        sys.exit("fork server: the run ended without an exit status")
    status += chunk
code = struct.unpack("!i", status)[0]
sys.exit(code if code >= 0 else 128 - code)
'''


def write_shim(path: Path, script: str, socket_path: str) -> None:
    """An executable at ``path`` that runs console script ``script`` in the fork server."""
    path.write_text(SHIM.format(python=os.path.normpath(sys.executable), socket_path=socket_path, script=script))
    path.chmod(0o755)


def run_as_script(entry) -> None:
    """``sys.exit(entry())`` as the interpreter finishes a script, then ``os._exit``.

    Exit codes, messages and tracebacks are the interpreter's, and atexit handlers and non-daemon
    threads run as at a normal exit. Only the final teardown of the modules is skipped: in a forked
    child it would write to every inherited object and so copy the server's whole heap (about 5 s
    per run)."""
    try:
        code = entry()
    except SystemExit as stop:
        code = stop.code
    except BaseException:
        sys.excepthook(*sys.exc_info())
        code = 1
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    try:
        threading._shutdown()  # join non-daemon threads, as interpreter shutdown does
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code & 0xFF)


if __name__ == "__main__":
    run_as_script(serve(sys.argv[1]))
