"""Every command in the README, recipes/ and docs/ runs, as written but for its sizes.

The commands come from the Markdown itself (:mod:`doc_commands`), so a doc cannot drift from the
code: rename a flag and the test of the doc that still shows the old one fails. They run in scratch
copies of the repository's layout, in order (set-up, recording, training, then the commands that
read what those wrote), each through the real console script, with the size rewrites of
docs/testing.md. A successful command must also print no traceback.

Under pytest-xdist the commands are split into one shard per worker (:func:`doc_commands.shards`),
each in its own workspace with every command it needs before it (a recording that two shards read
runs in both), and each shard is one ``xdist_group``, so ``--dist loadgroup`` keeps it on one worker.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

import doc_commands as dc
import forkserver
from clitools import FORKED_SCRIPTS, cli_environment, fork_server_socket
from kdp_lerobot.env.registration import MAX_STEPS_VAR

REPO = dc.REPO
VENV = Path(sys.executable).parent.parent
HANG_GUARD_S = 600  # a guard against hangs only, not a timing assertion
README_TEST_COMMAND = "bash scripts/setup_venv.sh && .venv/bin/python -m pytest -q -n auto --dist loadgroup"
SETUP = "bash scripts/setup_venv.sh"
COMMANDS = dc.ordered_commands()
#: One shard per xdist worker (all commands in one shard without xdist).
SHARDS = dc.shards(COMMANDS, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
RUNS = [
    pytest.param(COMMANDS[i], k, id=f"{k}:{COMMANDS[i].source}", marks=pytest.mark.xdist_group(f"docs-commands-{k}"))
    for k, shard in enumerate(SHARDS) for i in shard
]


@pytest.fixture(scope="module")
def workspaces(tmp_path_factory) -> dict[int, Path]:
    return {}


@pytest.fixture(scope="module")
def fork_server() -> str | None:
    """The socket of this worker's fork server (:func:`clitools.fork_server_socket`), or None
    where ``KDP_TEST_NO_FORKSERVER=1`` asks for plain processes."""
    return fork_server_socket()


def _venv_view(target: Path, socket_path: str | None) -> None:
    """``.venv`` of a workspace: the test venv itself, or (with a fork server) a folder of links
    to it whose ``bin/`` runs the :data:`FORKED_SCRIPTS` and ``python FILE.py`` through the server."""
    if socket_path is None:
        target.symlink_to(VENV)
        return
    target.mkdir()
    for entry in VENV.iterdir():
        if entry.name != "bin":
            (target / entry.name).symlink_to(entry)
    (target / "bin").mkdir()
    for entry in (VENV / "bin").iterdir():
        if entry.name.startswith(FORKED_SCRIPTS):
            forkserver.write_shim(target / "bin" / entry.name, entry.name, socket_path)
        elif entry.name == "python":  # ``.venv/bin/python scripts/...``: the same import saving
            forkserver.write_python_shim(target / "bin" / "python", entry, socket_path)
        else:
            (target / "bin" / entry.name).symlink_to(entry)


@pytest.fixture
def workspace(workspaces, shard: int, fork_server, tmp_path_factory) -> Path:
    """The repository's layout for one shard, where its commands may write: docs/, datasets/ and
    scripts/ are copies (commands write figures and results there); tests and checkpoints are
    links, and the venv is a link or a folder of links (:func:`_venv_view`)."""
    if shard not in workspaces:
        ws = tmp_path_factory.mktemp(f"docs_workspace_{shard}")
        for name in ("docs", "datasets", "scripts"):
            shutil.copytree(REPO / name, ws / name)
        for name in ("checkpoints", "tests", "pyproject.toml"):
            (ws / name).symlink_to(REPO / name)
        _venv_view(ws / ".venv", fork_server)
        workspaces[shard] = ws
    return workspaces[shard]


def _env(cmd: dc.DocCommand) -> dict[str, str]:
    env = cli_environment()
    limit = dc.episode_limit(cmd)
    if limit is not None:
        env[MAX_STEPS_VAR] = str(limit)
    else:
        env.pop(MAX_STEPS_VAR, None)
    return env


def _run(text: str, cwd: Path, env: dict[str, str], kind: str = "shell") -> subprocess.CompletedProcess:
    argv = ["bash", "-euo", "pipefail", "-c", text] if kind == "shell" else [str(VENV / "bin" / "python"), "-c", text]
    return subprocess.run(argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          timeout=HANG_GUARD_S)


def _flag(text: str, name: str) -> str | None:
    """The value of ``--name value`` or ``--name=value`` in a command line."""
    values = dc.flag_values(shlex.split(text.replace("\n", " ")), (name,))
    return values[0] if values else None


def _check_outputs(text: str, ws: Path, started: float) -> None:
    """What each program promises to write, read back (beyond its exit code)."""
    program = text.split()[0].rsplit("/", 1)[-1]
    if program == "kdp-record":
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        root = ws / _flag(text, "--root")
        ds = LeRobotDataset(_flag(text, "--repo-id"), root=root)
        assert ds.num_episodes >= 1 and (root / "README.md").is_file()
    elif program in ("kdp-train", "lerobot-train"):
        out_dir = ws / (_flag(text, "--output-dir") or _flag(text, "--output_dir"))
        steps = int(_flag(text, "--steps"))
        last = out_dir / "checkpoints" / "last" / "pretrained_model"
        assert (last / "config.json").is_file() and (last / "model.safetensors").is_file()
        assert (out_dir / "checkpoints" / f"{steps:06d}").is_dir(), "no checkpoint at the last step"
    elif program == "kdp-gate":
        ckpt = ws / _flag(text, "--output-dir") / "pretrained_model"
        switch, record = ("brake_gate", "kdp_brake_gate.json") if _flag(text, "--gate") == "brake" else ("start_gate", "kdp_gate.json")
        assert json.loads((ckpt / "config.json").read_text())[switch] is True and (ckpt / record).is_file()
    elif program == "lerobot-eval":
        given = _flag(text, "--output_dir")
        found = [ws / given / "eval_info.json"] if given else [
            p for p in (ws / "outputs" / "eval").rglob("eval_info.json") if p.stat().st_mtime >= started]
        assert found and found[0].is_file(), "lerobot-eval wrote no eval_info.json"
        overall = json.loads(found[0].read_text())["overall"]
        assert overall["n_episodes"] == int(_flag(text, "--eval.n_episodes"))
        assert overall["video_paths"], "lerobot-eval rendered no video"
        for video in overall["video_paths"]:
            path = Path(video) if Path(video).is_absolute() else ws / video
            assert path.is_file() and path.stat().st_size > 0, video
    elif program == "kdp-benchmark" and _flag(text, "--out") and "$" not in text:
        result = json.loads((ws / _flag(text, "--out") / "results.json").read_text())
        n = int(_flag(text, "--episodes"))
        assert len(result["episodes"]) == n * len(result["summary"])
        assert all(ep["steps"] <= dc.SHRUNK_EPISODE_STEPS for ep in result["episodes"])
    elif program == "kdp-select" and "$" not in text:
        run = ws / _flag(text, "--run")
        record = json.loads((ws / (_flag(text, "--out") or f"{_flag(text, '--run')}/selection") / "selection.json").read_text())
        steps = sorted(int(d.name) for d in (run / "checkpoints").iterdir() if d.name.isdigit())
        assert [r["step"] for r in record["checkpoints"]] == steps, "a checkpoint of the run was not scored"
        assert (run / "checkpoints" / "best" / "pretrained_model" / "config.json").is_file()


@pytest.mark.parametrize(("cmd", "shard"), RUNS)
def test_documented_command_runs(cmd: dc.DocCommand, shard: int, workspace: Path):
    text = dc.runnable_text(cmd)
    if cmd.kind == "shell" and text.startswith(SETUP):
        # The set-up installs the project into the venv: it runs in the repository, never in the
        # scratch copy (an editable install there would point the venv at a folder that goes away).
        setup = _run(SETUP, REPO, _env(cmd))
        assert setup.returncode == 0, setup.stdout[-4000:]
        rest = text[len(SETUP):].strip()
        assert rest.startswith("&&"), f"{cmd.source}: unexpected set-up command {text!r}"
        text = rest[2:].strip()
        if cmd.text == README_TEST_COMMAND:
            # This is the suite itself: check CI runs exactly this command instead of recursing.
            ci = (REPO / ".ci" / "run").read_text()
            assert README_TEST_COMMAND in ci, ".ci/run does not run the README's test command"
            return
    expect_push_failure = "--push-to-hub" in text
    started = time.time() - 1.0
    proc = _run(text, workspace, _env(cmd), cmd.kind)
    out = proc.stdout
    where = f"{cmd.source} (also in {', '.join(cmd.files[1:])})" if len(cmd.files) > 1 else cmd.source
    if expect_push_failure:
        # No hub here: the upload must fail cleanly, after the dataset is finalized on disk.
        assert proc.returncode != 0, f"{where}: a push without network succeeded?\n{out[-3000:]}"
        assert "push" in out.lower() and "Traceback" not in out, f"{where}: unclear push failure:\n{out[-3000:]}"
        _check_outputs(text.replace("--push-to-hub", ""), workspace, started)
        return
    assert proc.returncode == 0, f"{where}: exited {proc.returncode}\n$ {text}\n{out[-6000:]}"
    assert "Traceback" not in out, f"{where}: printed a traceback\n{out[-6000:]}"
    assert "XDG_RUNTIME_DIR" not in out, f"{where}: the headless renderer is not silent"
    if cmd.kind == "shell":
        _check_outputs(text, workspace, started)


def test_fork_server_runs_a_script_as_its_installed_wrapper_does(fork_server, tmp_path):
    """A console script through the fork server's shim gives what the installed wrapper gives: the
    same exit code and messages for bad input, in the caller's cwd and environment."""
    if fork_server is None:
        pytest.skip("KDP_TEST_NO_FORKSERVER=1: the documented commands run as plain processes")
    _venv_view(tmp_path / ".venv", fork_server)
    env = cli_environment()
    line = ".venv/bin/kdp-select --run outputs/missing_run --threads 0"
    shim = _run(line, tmp_path, env)
    real = _run(line.replace(".venv", str(VENV)), tmp_path, env)
    assert shim.returncode == real.returncode == 2
    assert shim.stdout.replace(str(VENV), ".venv") == real.stdout.replace(str(VENV), ".venv")
    assert "argument --threads: must be >= 1, got 0" in shim.stdout
    # The child works in the shim's cwd: a relative folder that exists there only.
    (tmp_path / "outputs" / "empty_run").mkdir(parents=True)
    empty = _run(".venv/bin/kdp-select --run outputs/empty_run", tmp_path, env)
    assert empty.returncode != 0 and "is not a folder" not in empty.stdout and "empty_run" in empty.stdout
    # ... and imports kdp_lerobot afresh under the shim's environment (the envs read the variable
    # when they are registered).
    bad = _run(".venv/bin/kdp-benchmark --policy expert --episodes 1", tmp_path, {**env, MAX_STEPS_VAR: "zero"})
    assert bad.returncode != 0 and f"{MAX_STEPS_VAR} must be a positive integer" in bad.stdout


def test_fork_server_runs_a_python_file_as_the_interpreter_does(fork_server, tmp_path):
    """``.venv/bin/python FILE.py ARGS`` through the workspace's python shim gives what the real
    interpreter gives (argv, sys.path[0], __name__, exit code, messages); other command lines go
    to the real interpreter unchanged."""
    if fork_server is None:
        pytest.skip("KDP_TEST_NO_FORKSERVER=1: the documented commands run as plain processes")
    _venv_view(tmp_path / ".venv", fork_server)
    (tmp_path / "scripts").mkdir()
    (tmp_path / "scripts" / "helper.py").write_text("WORD = 'from the script folder'\n")
    (tmp_path / "scripts" / "probe.py").write_text(
        "import os, sys\nimport helper\n"
        "print(__name__, sys.argv, os.path.basename(sys.path[0]), helper.WORD, os.environ.get('PROBE'))\n"
        "sys.exit(int(sys.argv[1]))\n")
    (tmp_path / "scripts" / "plain.py").write_text("print('no sys.exit')\n")
    env = {**cli_environment(), "PROBE": "seen"}
    runs = []
    for line in (".venv/bin/python scripts/probe.py 3 'two words'", ".venv/bin/python scripts/plain.py",
                 ".venv/bin/python -c 'import sys; print(sys.argv)' x"):
        shim = _run(line, tmp_path, env)
        real = _run(line.replace(".venv", str(VENV)), tmp_path, env)
        assert (shim.returncode, shim.stdout) == (real.returncode, real.stdout), line
        runs.append(shim)
    first, _, last = runs
    assert last.returncode == 0 and "['-c', 'x']" in last.stdout
    assert first.returncode == 3
    assert "__main__ ['scripts/probe.py', '3', 'two words'] scripts from the script folder seen" in first.stdout
    # A script's bad input: the same argparse message and exit code as a plain run.
    (tmp_path / "docs").mkdir()
    line = ".venv/bin/python " + str(REPO / "scripts" / "seed_summary.py") + " --paired --model a docs/x.json"
    shim, real = _run(line, tmp_path, env), _run(line.replace(".venv", str(VENV)), tmp_path, env)
    assert shim.returncode == real.returncode == 2 and shim.stdout == real.stdout
    assert "--paired compares exactly two --model groups" in shim.stdout


def test_every_doc_command_is_literal():
    """Commands are complete lines a user can paste: no `...`, no `[optional]` parts, no bare
    console scripts or Python that only work in an activated venv (shell tools like cp are fine)."""
    bad = []
    for cmd in COMMANDS:
        if cmd.kind != "shell":
            continue
        first = cmd.text.split()[0]
        if "..." in cmd.text or " [" in cmd.text:
            bad.append(f"{cmd.source}: not a literal command: {cmd.text[:120]}")
        if first in ("python", "python3", "pip", "pytest") or first.startswith(("lerobot-", "kdp-")):
            bad.append(f"{cmd.source}: starts with {first!r}; write .venv/bin/{first}")
    assert not bad, "\n".join(bad)


def test_every_documented_command_is_found():
    """The extractor sees the commands it should (a guard against a parser that finds nothing)."""
    sources = {c.source.split(":")[0] for c in COMMANDS}
    assert {"README.md", "recipes/README.md", "docs/results.md", "datasets/README.md"} <= sources
    programs = {c.text.split()[0].rsplit("/", 1)[-1] for c in COMMANDS if c.kind == "shell"}
    assert {"kdp-record", "kdp-train", "lerobot-train", "lerobot-eval", "kdp-benchmark", "kdp-analyze"} <= programs
    readme_eval = [c for c in COMMANDS if "lerobot-eval" in c.text and c.source.startswith("README.md")]
    assert readme_eval and "--eval.batch_size=5" in readme_eval[0].text


def test_testing_doc_lists_the_rewrites():
    text = (REPO / "docs" / "testing.md").read_text()
    assert dc.rules_markdown() in text, "docs/testing.md is out of date: paste doc_commands.rules_markdown()"


def test_shrinking_rules():
    assert dc.shrink("kdp-train --steps 20000 --save-freq 5000") == "kdp-train --steps 4 --save-freq 1"
    assert dc.shrink("lerobot-train --steps=12000 --save_freq=5000") == "lerobot-train --steps=2 --save_freq=1"
    assert dc.shrink("x --policy a/checkpoints/015000/pretrained_model --seed 100000") == \
        "x --policy a/checkpoints/000003/pretrained_model --seed 100000"
    assert dc.shrink("lerobot-eval --eval.n_episodes=10 --eval.batch_size=5") == \
        "lerobot-eval --eval.n_episodes=2 --eval.batch_size=2"
    assert dc.shrink("lerobot-eval --eval.batch_size=1") == "lerobot-eval --eval.batch_size=1"
    with pytest.raises(ValueError, match="004000"):
        dc.shrink("x --policy a/checkpoints/004000/pretrained_model")
    assert dc.shrink("for seed in 0 1 2; do kdp-train --seed $seed; done") == \
        "for seed in 0; do kdp-train --seed $seed; done"
    loop = "for s in 005000 010000; do\n  echo $s\ndone"
    [(_, got)] = dc._shell_commands(list(enumerate(loop.splitlines(), 1)))
    assert dc.shrink(got) == "for s in 000001 000002; do\necho $s\ndone"


def test_shards_hold_what_their_commands_read():
    """Every command runs in exactly the shards that need it: each shard holds, before each of its
    commands, every earlier command that writes a path it reads, and every command is in a shard."""
    needs = dc.prerequisites(COMMANDS)
    for n in (1, 2, 3):
        shards = dc.shards(COMMANDS, n)
        assert set().union(*map(set, shards)) == set(range(len(COMMANDS)))
        for shard in shards:
            assert shard == sorted(shard) and all(needs[j] <= set(shard) for j in shard)
    assert dc.shards(COMMANDS, 1) == [list(range(len(COMMANDS)))]


def test_command_paths_and_prerequisites():
    cmd = dc.DocCommand("x.md:1", "shell", "for run in a b; do .venv/bin/kdp-benchmark --policy "
                        "outputs/train/$run/checkpoints/last --out outputs/bench/${run}_x; done")
    assert dc.writes(cmd) == {"outputs/bench/a_x"}  # the shrunk loop runs its first item only
    assert dc.reads(cmd) == {"outputs/train/a/checkpoints/last"}
    assert dc.overlaps("outputs/train/a", "outputs/train/a/checkpoints/last")
    assert not dc.overlaps("outputs/train/a", "outputs/train/ab")
    assert dc.overlaps("outputs/bench/r1_s*", "outputs/bench/r1_s$seed")
    record = dc.DocCommand("x.md:2", "shell", ".venv/bin/kdp-record --root outputs/d --repo-id local/d")
    train = dc.DocCommand("x.md:3", "shell", ".venv/bin/kdp-train --dataset-root outputs/d --output-dir outputs/t")
    other = dc.DocCommand("x.md:4", "shell", ".venv/bin/kdp-benchmark --policy expert --out outputs/e")
    copy = dc.DocCommand("x.md:5", "shell", "cp outputs/e/results.json docs/results/e.json")
    table = dc.DocCommand("x.md:6", "shell", ".venv/bin/python scripts/results_table.py docs/results/e.json outputs/t")
    assert dc.prerequisites([record, train, other, copy, table]) == [set(), {0}, set(), {2}, {0, 1, 2, 3}]
    setups = [dc.DocCommand(f"x.md:{i}", "shell", f"bash scripts/setup_venv.sh && .venv/bin/kdp-{i}") for i in (1, 2)]
    assert dc.prerequisites(setups) == [set(), {0}], "set-ups install into one venv: never at once"
    pick = dc.DocCommand("x.md:7", "shell", ".venv/bin/kdp-select --run outputs/t --episodes 20")
    best = dc.DocCommand("x.md:8", "shell", ".venv/bin/kdp-benchmark --policy outputs/t/checkpoints/best/pretrained_model")
    assert dc.writes(pick) == {"outputs/t/checkpoints/best", "outputs/t/selection"}
    assert dc.reads(pick) == {"outputs/t"}
    assert dc.prerequisites([record, train, pick, best]) == [set(), {0}, {0, 1}, {0, 1, 2}]
    styles = dc.DocCommand("x.md:9", "shell", "for style in a b; do .venv/bin/kdp-record --root outputs/d_${style} "
                           "--repo-id local/d_${style} --expert-style ${style}; done")
    assert dc.phase(styles) == dc.phase(record) == 1 and dc.phase(train) == 2  # recordings run with the real limits
    dagger = dc.DocCommand("x.md:10", "shell", ".venv/bin/kdp-record --root outputs/r1 --policy outputs/t/p --beta 0.3")
    assert [dc.episode_limit(c) for c in (record, styles, dagger, train)] == [
        None, None, dc.SHRUNK_DAGGER_EPISODE_STEPS, dc.SHRUNK_EPISODE_STEPS]
    assert dc.writes(styles) == {"outputs/d_a"}  # the shrunk loop records its first style only


def test_every_output_a_command_reads_is_written_before_it():
    """A command that reads ``outputs/...`` runs after a command that writes it, in the shrunk
    docs: a loop runs its first item only, so a later command may not read what only the loop's
    other items would write (use a glob over the items, or the copies in docs/results)."""
    written = [dc.writes(c) for c in COMMANDS]
    missing = []
    for j, cmd in enumerate(COMMANDS):
        for path in dc.reads(cmd):
            own = dc.feeds(written[j], {path})  # a loop reading what it wrote itself
            if path.startswith("outputs/") and not own and not any(dc.feeds(written[i], {path}) for i in range(j)):
                missing.append(f"{cmd.source}: reads {path}, which no command before it writes")
    assert not missing, "\n".join(missing)


def test_a_recording_that_drives_with_a_trained_checkpoint_runs_after_the_training(monkeypatch):
    docs = [("x.md:1", ".venv/bin/kdp-record --root outputs/d --repo-id local/d"),
            ("x.md:2", ".venv/bin/kdp-record --root outputs/g --repo-id local/g --policy outputs/t/checkpoints/last"),
            ("x.md:3", ".venv/bin/kdp-record --root outputs/m --repo-id local/m --merge outputs/d outputs/g"),
            ("x.md:4", ".venv/bin/kdp-train --dataset-root outputs/d --output-dir outputs/t"),
            ("x.md:5", ".venv/bin/kdp-train --dataset-root outputs/m --output-dir outputs/t2")]
    monkeypatch.setattr(dc, "all_commands", lambda: [dc.DocCommand(s, "shell", t) for s, t in docs])
    assert [c.source for c in dc.ordered_commands()] == ["x.md:1", "x.md:4", "x.md:2", "x.md:3", "x.md:5"]
