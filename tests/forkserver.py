"""A fork server for the tests' console-script runs: import the heavy libraries once, fork per run.

About 200 documented commands and a few dozen other CLI runs happen in the suite, each a fresh
``.venv/bin/kdp-*`` or ``lerobot-*`` process, and each of those spends about 10 CPU-seconds
importing torch, LeRobot, diffusers and highway-env before it does its few shrunk steps. This
server imports them once; a run is then a ``fork()`` of it that becomes the console script: the
child takes the caller's stdin/stdout/stderr (passed over a Unix socket), working directory,
environment and argv, and calls the script's entry point exactly as the installed wrapper does
(``sys.exit(main())``), so argparse, exit codes, tracebacks and atexit handlers are the script's
own (:func:`run_as_script`). Only third-party libraries are preloaded: ``kdp_lerobot`` reads
``KDP_MAX_EPISODE_STEPS`` when it registers the envs, so it is imported fresh in every child,
with that child's environment.

The caller is a shim with the console script's name (:func:`write_shim`), so shell commands, loops
included, run unchanged: ``.venv/bin/kdp-train ...`` in a test workspace is the shim. The shim
forwards the signals it gets to its run and ends as the run ends (with its exit code, or killed by
the same signal), and a shim that is killed takes its run down with it, so a test that signals or
kills a console-script process sees what it would see of the installed script.

    python forkserver.py SOCKET   # prints "ready" once it accepts runs
"""

from __future__ import annotations

import atexit
import gc
import importlib
import json
import os
import select
import signal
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
    if request["script"] is None:  # ``python FILE ARGS``: the file runs as __main__, as the interpreter runs it
        import runpy

        path = request["argv"][1]
        sys.argv = request["argv"][1:]
        sys.path[0] = os.path.dirname(os.path.realpath(path))  # the interpreter's sys.path[0] for a script

        def run_file() -> None:  # a script that ends without sys.exit() exits 0
            runpy.run_path(path, run_name="__main__")

        return run_file
    sys.argv = request["argv"]
    sys.path[0] = os.path.dirname(sys.executable)  # where the installed wrapper would put it
    (ep,) = entry_points(group="console_scripts", name=request["script"])
    return ep.load()


def serve(path: str):
    """Accept runs until killed or orphaned. Returns (in a forked child only) the entry point to call."""
    parent = os.getppid()
    for name in PRELOAD:
        importlib.import_module(name)
    gc.freeze()  # the children's collections then leave the preloaded objects (and their pages) alone
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(path)
    server.listen(16)
    print("ready", flush=True)
    running: dict[int, socket.socket] = {}  # child pid -> the shim waiting for its exit status
    hangups = select.poll()  # a shim never writes after its request: its hang-up means it was killed
    hangups.register(server, select.POLLIN)
    while os.getppid() == parent:  # the test process that started the server is gone: stop too
        for fd, event in hangups.poll(50):
            if fd != server.fileno():
                # The shim is gone; its run goes too, as a plain process would have with it.
                pid = next(p for p, c in running.items() if c.fileno() == fd)
                hangups.unregister(fd)
                os.kill(pid, signal.SIGKILL)
                continue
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
            try:
                conn.sendall(_STATUS.pack(pid))  # the shim forwards its signals to this pid
            except OSError:
                pass  # the shim is already gone: the poll sees it next
            # POLLRDHUP, not POLLIN: the request may still be unread by the child.
            hangups.register(conn, select.POLLRDHUP)
        while running:
            pid, status = os.waitpid(-1, os.WNOHANG)
            if pid == 0:
                break
            conn = running.pop(pid)
            try:
                hangups.unregister(conn)
            except KeyError:
                pass  # unregistered when its shim hung up
            try:
                conn.sendall(_STATUS.pack(os.waitstatus_to_exitcode(status)))
            except OSError:
                pass  # the shim is gone (killed by a timeout): nobody to tell
            conn.close()
    sys.exit(0)


SHIM = '''#!{python} -IS
# A console script run by the test fork server (tests/forkserver.py).
import json, os, signal, socket, struct, sys


def receive_int():
    data = b""
    while len(data) < 4:
        chunk = conn.recv(4 - len(data))
        if not chunk:
            sys.exit("fork server: the run ended without an exit status")
        data += chunk
    return struct.unpack("!i", data)[0]


{preamble}conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
conn.connect({socket_path!r})
request = json.dumps({{"script": {script!r}, "argv": sys.argv, "cwd": os.getcwd(), "env": dict(os.environ)}}).encode()
socket.send_fds(conn, [struct.pack("!I", len(request))], [0, 1, 2])
conn.sendall(request)
run = receive_int()


def forward(signum, frame):  # the run gets the signals the shim gets
    try:
        os.kill(run, signum)
    except ProcessLookupError:
        pass  # it has just ended: its status is on the way


for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2):
    signal.signal(signum, forward)
code = receive_int()
if code < 0:  # the run died of a signal: so does the shim, for the caller's returncode
    if -code not in (signal.SIGKILL, signal.SIGSTOP):
        signal.signal(-code, signal.SIG_DFL)
    os.kill(os.getpid(), -code)
sys.exit(code)
'''


#: The start of a ``python`` shim: anything but ``python FILE.py ARGS`` (``-m``, ``-c``, options,
#: no arguments) is handed to the real interpreter unchanged.
PYTHON_PREAMBLE = '''if len(sys.argv) < 2 or not sys.argv[1].endswith(".py") or sys.argv[1].startswith("-"):
    os.execv({real!r}, [{real!r}] + sys.argv[1:])
'''


def write_shim(path: Path, script: str | None, socket_path: str, preamble: str = "") -> None:
    """An executable at ``path`` that runs console script ``script`` in the fork server (None: the
    Python file named by its first argument, see :func:`write_python_shim`)."""
    path.write_text(SHIM.format(python=os.path.normpath(sys.executable), socket_path=socket_path, script=script,
                                preamble=preamble))
    path.chmod(0o755)


def write_python_shim(path: Path, real_python: Path, socket_path: str) -> None:
    """An executable at ``path`` that runs ``python FILE.py ARGS`` in the fork server (the file as
    ``__main__``, with the interpreter's ``sys.argv`` and ``sys.path[0]``) and execs
    ``real_python`` for any other command line."""
    write_shim(path, None, socket_path, PYTHON_PREAMBLE.format(real=str(real_python)))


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
