"""Every command the docs show, extracted from the Markdown and shrunk for the tests.

The docs are the user's interface, so ``tests/test_docs_commands.py`` runs what they say, verbatim
but for the sizes below. A command is

- a line (``\\``-continued lines joined, ``for ... done`` loops kept whole) of a fenced ``bash`` /
  ``sh`` block, or
- an inline code span in a table row that starts with a program (``.venv/bin/...``, ``bash ...``),
- and every fenced ``python`` block is a snippet that runs as a script.

The sizes are shrunk by the rewrites in :data:`RULES` (rendered into docs/testing.md, which a test
keeps in step with this file). Nothing else about a command changes: its program, its flags and
its paths are the ones a user copies.
"""

from __future__ import annotations

import re
import shlex
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: The Markdown files whose commands are run (globs relative to the repository root), in this
#: order: the results journal before the report, whose commands read what the journal's runs wrote.
DOC_GLOBS = ("README.md", "recipes/*.md", "datasets/README.md", "datasets/*/README.md", "docs/[!r]*.md",
             "docs/results_journal.md", "docs/*.md")

#: What starts a command inside an inline code span (a span with a program but no arguments is a
#: mention, not a command).
PROGRAM = re.compile(r"^(\.venv/bin/\S+|bash scripts/\S+|python\S* |lerobot-\w+ |kdp-\w+ )")

#: The divisor of training step counts and of LeRobot's zero-padded checkpoint names (005000 ->
#: 000001), so a doc's checkpoint of step k * 5000 is the shrunk run's checkpoint k.
STEP_DIVISOR = 5000
#: Episode time limit in the shrunk commands (``KDP_MAX_EPISODE_STEPS``), except for recording:
#: the recorder keeps only episodes the expert finished, which needs the scenarios' own limits.
SHRUNK_EPISODE_STEPS = 25
#: The time limit of a shrunk DAgger recording (``kdp-record --policy``), which keeps every
#: episode: a barely trained policy often drives until the scenario's own limit (500-600
#: decisions, most of the docs test's time), while this still reaches the junctions' yield lines.
SHRUNK_DAGGER_EPISODE_STEPS = 150
#: Placeholders a user fills in.
PLACEHOLDERS = {"<user>": "local", "<hf_user>": "local"}


@dataclass(frozen=True)
class Rule:
    pattern: str  # regex on the command text
    replace: Callable[[re.Match], str] | str
    said: str  # docs/testing.md: what the docs say ...
    runs: str  # ... and what the test runs instead

    def apply(self, text: str) -> str:
        return re.sub(self.pattern, self.replace, text, flags=re.MULTILINE)


def _steps(m: re.Match) -> str:
    return f"{m.group(1)}{max(1, int(m.group(2)) // STEP_DIVISOR)}"


def _checkpoint(m: re.Match) -> str:
    n = int(m.group(0))
    if n % STEP_DIVISOR:
        raise ValueError(f"checkpoint name {m.group(0)} is not a multiple of {STEP_DIVISOR}: "
                         "the shrunk run has no matching checkpoint (see docs/testing.md)")
    return f"{n // STEP_DIVISOR:06d}"


def _gpu_recipe(m: re.Match) -> str:
    return re.sub(r"--steps=\d+", "--steps=1", m.group(0).replace("--policy.device=cuda", "--policy.device=cpu"))


def _append(flags: str) -> Callable[[re.Match], str]:
    return lambda m: m.group(0) + " " + flags


RULES: tuple[Rule, ...] = (
    Rule(r"(--episodes[ =])(\d+)", r"\g<1>1", "`--episodes N`", "`--episodes 1` (per scenario)"),
    Rule(r"(--eval\.n_episodes=)(\d+)", r"\g<1>2", "`--eval.n_episodes=N`", "`--eval.n_episodes=2`"),
    Rule(r"(--eval\.batch_size=)([2-9]|\d\d+)\b", r"\g<1>2", "`--eval.batch_size=N`, N > 1",
         "`--eval.batch_size=2`: still several envs, so LeRobot's async vector env runs"),
    Rule(r"(--steps[ =]|--save-freq[ =]|--save_freq=|--env_eval_freq=)(\d+)", _steps,
         "`--steps N`, `--save-freq N`, `--save_freq=N`, `--env_eval_freq=N`",
         f"N / {STEP_DIVISOR}, at least 1"),
    Rule(r"(?<![\w.])0\d{5}(?![\w.])", _checkpoint, "a checkpoint name `NNNNNN` (LeRobot's zero-padded step)",
         f"NNNNNN / {STEP_DIVISOR}: the same checkpoint of the shrunk run (a name that is no multiple of "
         f"{STEP_DIVISOR} is an error)"),
    Rule(r"(--threads )(\d+)(?:,\d+)+", r"\g<1>\g<2>", "a thread sweep `--threads A,B`", "`--threads A`"),
    Rule(r"(--temporal-ensemble-coeff )([^\s,]+)(?:,[^\s,]+)+", r"\g<1>\g<2>",
         "a sweep `--temporal-ensemble-coeff A,B` (scripts/hard_episodes.py)", "`--temporal-ensemble-coeff A`"),
    Rule(r"(for seed in )(\d+)(?: \d+)+", r"\g<1>\g<2>", "a loop over training seeds `for seed in A B C`",
         "`for seed in A` (one seed)"),
    Rule(r"(for run in )([^\s;]+)(?: [^\s;]+)+", r"\g<1>\g<2>", "a loop over trained runs `for run in A B C`",
         "`for run in A` (one run: the others differ only in the folder they read; no later command may read their outputs)"),
    Rule(r"(for style in )([^\s;]+)(?: [^\s;]+)+", r"\g<1>\g<2>", "a loop over expert styles `for style in A B`",
         "`for style in A` (one style: the others differ only in `--expert-style` and their folders; a later "
         "command reads their outputs only inside the same loop)"),
    Rule(r"(for step in )([^\s;]+)(?: [^\s;]+)+", r"\g<1>\g<2>", "a loop over checkpoints `for step in A B C`",
         "`for step in A` (one checkpoint)"),
    Rule(r"(--seconds )([\d.]+)", r"\g<1>0.2", "`--seconds S`", "`--seconds 0.2`"),
    Rule(r"(--rounds )(\d+)", r"\g<1>1", "`--rounds N`", "`--rounds 1`"),
    Rule(r"(--repeats )(\d+)", r"\g<1>2", "`--repeats N`", "`--repeats 2`"),
    Rule(r"scripts/bench_checkpoint_latency\.py(?!.*--repeats)[^\n]*", _append("--repeats 2"),
         "`scripts/bench_checkpoint_latency.py` without `--repeats`", "`--repeats 2` added (default 30)"),
    Rule(r"scripts/bench_presets\.py[^\n]*", _append("--presets small"), "`scripts/bench_presets.py`",
         "`--presets small` added (the giant preset alone takes minutes)"),
    Rule(r"scripts/bench_policy\.py[^\n]*", _append("--quick"), "`scripts/bench_policy.py`",
         "`--quick` added (a few repeats, no giant training step)"),
    Rule(r"scripts/bench_inference_backends\.py[^\n]*", _append("--quick"), "`scripts/bench_inference_backends.py`",
         "`--quick` added (a few denoising steps, one repeat, no compilation)"),
    Rule(r"^(?=.*--policy\.device=cuda).*$", _gpu_recipe, "a GPU recipe (`--policy.device=cuda`)",
         "`--policy.device=cpu --steps=1` (the tests have no GPU)"),
    Rule(r"-m pytest \S[^\n]*", _append("--collect-only"), "pytest with test paths",
         "`--collect-only` added (the suite runs those tests itself)"),
)


def shrink(command: str) -> str:
    for placeholder, value in PLACEHOLDERS.items():
        command = command.replace(placeholder, value)
    for rule in RULES:
        command = rule.apply(command)
    return command


def rules_markdown() -> str:
    """The table of rewrites, as docs/testing.md shows it."""
    rows = ["| what the docs say | what the test runs |", "|---|---|"]
    for rule in RULES:
        rows.append(f"| {rule.said} | {rule.runs} |")
    rows.append(f"| every command but `kdp-record` | `KDP_MAX_EPISODE_STEPS={SHRUNK_EPISODE_STEPS}` in its environment "
                "(caps every scenario's time limit; the recorder keeps only finished episodes, so it runs "
                "with the real limits) |")
    rows.append("| `scripts/bench_checkpoint_latency.py --standing` | the scenarios' own time limits (it times "
                "observations of a standing ego, which the expert reaches only at the yield lines) |")
    rows.append(f"| a DAgger recording (`kdp-record` with `--policy`) | `KDP_MAX_EPISODE_STEPS={SHRUNK_DAGGER_EPISODE_STEPS}` (a DAgger "
                "recording keeps every episode, and a barely trained policy would drive to the real limit) |")
    rows.append("| " + ", ".join(f"`{k}`" for k in PLACEHOLDERS) + f" | `{next(iter(PLACEHOLDERS.values()))}` |")
    return "\n".join(rows)


@dataclass
class DocCommand:
    source: str  # "path:line"
    kind: str  # "shell" or "python"
    text: str  # as written (continuations joined for shell)
    files: list[str] = field(default_factory=list)

    @property
    def shrunk(self) -> str:
        return shrink(self.text) if self.kind == "shell" else self.text


_FENCE = re.compile(r"^(\s*)```(\w*)\s*$")
_SPAN = re.compile(r"`([^`\n]+)`")


def _shell_commands(lines: list[tuple[int, str]]) -> list[tuple[int, str]]:
    """Logical commands of a shell block: continuations joined, comments dropped, loops kept whole."""
    logical: list[tuple[int, str]] = []  # (first line number, one line with its continuations joined)
    buf: list[str] = []
    start = 0
    for lineno, raw in lines:
        line = raw.rstrip()
        if not buf and (not line.strip() or line.strip().startswith("#")):
            continue
        if not buf:
            start = lineno
        buf.append(line[:-1].strip() if line.endswith("\\") else line.strip())
        if not line.endswith("\\"):
            text = re.sub(r"\s+#[^'\"\n]*$", "", " ".join(buf))  # a trailing comment
            logical.append((start, text.strip()))
            buf = []
    if buf:
        raise ValueError(f"shell command at line {start} ends with a continuation")
    out: list[tuple[int, str]] = []
    group: list[str] = []
    depth = 0
    for lineno, text in logical:
        if not group:
            start = lineno
        group.append(text)
        words = re.findall(r"\b(for|while|until|done)\b", text)
        depth += len(words) - 2 * words.count("done")
        if depth <= 0:
            out.append((start, "\n".join(group)))
            group, depth = [], 0
    if group:
        raise ValueError(f"unterminated loop starting at line {start}")
    return out


def extract(path: Path) -> list[DocCommand]:
    rel = path.relative_to(REPO).as_posix()
    lines = path.read_text().splitlines()
    out: list[DocCommand] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if m:
            lang = m.group(2).lower()
            body: list[tuple[int, str]] = []
            j = i + 1
            while j < len(lines) and not _FENCE.match(lines[j]):
                body.append((j + 1, lines[j]))
                j += 1
            if lang in ("bash", "sh", "shell", "console"):
                out += [DocCommand(f"{rel}:{n}", "shell", t) for n, t in _shell_commands(body)]
            elif lang == "python":
                out.append(DocCommand(f"{rel}:{i + 2}", "python", "\n".join(t for _, t in body)))
            i = j + 1
            continue
        if lines[i].lstrip().startswith("|"):
            for span in _SPAN.findall(lines[i]):
                if PROGRAM.match(span):
                    out.append(DocCommand(f"{rel}:{i + 1}", "shell", span.strip()))
        i += 1
    return out


def doc_files() -> list[Path]:
    files: list[Path] = []
    for pattern in DOC_GLOBS:
        files += sorted(p for p in REPO.glob(pattern) if p.is_file() and p not in files)
    return files


def all_commands() -> list[DocCommand]:
    """Every documented command, each once (the first place it is written; later ones listed in ``files``)."""
    seen: dict[tuple[str, str], DocCommand] = {}
    for path in doc_files():
        for cmd in extract(path):
            key = (cmd.kind, cmd.text)
            if key in seen:
                seen[key].files.append(cmd.source)
            else:
                cmd.files.append(cmd.source)
                seen[key] = cmd
    return list(seen.values())


def phase(cmd: DocCommand) -> int:
    """Run order: set-up, recording, training, then everything that reads their outputs."""
    t = cmd.text
    if cmd.kind == "shell" and t.startswith("bash scripts/setup_venv.sh"):
        return 0
    # a recording, or a loop of recordings (e.g. over expert styles): the recorder needs the real limits
    if cmd.kind == "shell" and re.match(r"^(for [^\n]*?\bdo\b\s*)*\S*kdp-record\b", t):
        return 1
    if cmd.kind == "shell" and re.match(r"^\S*(kdp-train|lerobot-train)\b", t):
        return 2
    return 3


def ordered_commands() -> list[DocCommand]:
    """The commands in :func:`phase` order (doc order within a phase), except that a command that
    reads what a later phase writes runs after it (a DAgger recording that drives with a checkpoint
    the docs train, and everything that reads that recording)."""
    cmds = sorted(all_commands(), key=phase)  # stable: doc order within a phase
    written = [writes(c) for c in cmds]
    read = [reads(c) for c in cmds]
    phases = [phase(c) for c in cmds]
    # Who writes what j reads, among the commands before j and those of a later phase (a command
    # later in the same phase that writes the same path overwrites it and is no prerequisite).
    deps = [{i for i in range(len(cmds)) if i != j and (i < j or phases[i] > phases[j])
             and feeds(written[i], read[j])} for j in range(len(cmds))]
    order: list[int] = []
    left = list(range(len(cmds)))
    while left:
        ready = next((j for j in left if deps[j] <= set(order)), left[0])  # left[0]: a cycle, keep doc order
        order.append(ready)
        left.remove(ready)
    return [cmds[j] for j in order]


# -------------------------------------------------------------------------------------------------
# What a command writes and reads, so the commands can run in several workspaces at once.
# -------------------------------------------------------------------------------------------------
#: Flags whose value is a folder or file the command writes.
WRITE_FLAGS = ("--root", "--output-dir", "--output_dir", "--out")
#: Where commands write and read (relative to the repository root).
_PATH = re.compile(r"(?<![\w/.-])((?:outputs|docs|datasets)/[^\s'\";|&)]*)")


#: Latency on observations of a standing ego: the expert stands only at the junctions' yield lines,
#: which a capped episode never reaches (it drives until it finds one per scenario, a few seconds).
STANDING = re.compile(r"scripts/bench_checkpoint_latency\.py[^\n]*--standing")


def episode_limit(cmd: DocCommand) -> int | None:
    """The ``KDP_MAX_EPISODE_STEPS`` a command runs with (None: the scenarios' own limits)."""
    if STANDING.search(cmd.text):
        return None
    if phase(cmd) != 1:
        return SHRUNK_EPISODE_STEPS
    return SHRUNK_DAGGER_EPISODE_STEPS if re.search(r"\s--policy[ =]", cmd.text) else None


def runnable_text(cmd: DocCommand) -> str:
    """The text the test runs: the shrunk command, with ``<this folder>`` of a snippet filled in."""
    if cmd.kind == "python":
        return cmd.text.replace("<this folder>", str(Path(cmd.source.split(":")[0]).parent))
    return cmd.shrunk


_LOOP = re.compile(r"\bfor (\w+) in ([^;\n]*?);? *(?:\n|\bdo\b)")


def _unrolled(text: str) -> list[str]:
    """The text once per combination of its ``for VAR in ...`` loop values, with ``$VAR`` and
    ``${VAR}`` filled in (so ``outputs/train/$run`` names the folders the loop reads)."""
    variants = [text]
    for var, items in _LOOP.findall(text):
        pattern = re.compile(r"\$(?:\{%s\}|%s\b)" % (var, var))
        variants = [pattern.sub(item, v) for v in variants for item in items.split()]
    return variants


def flag_values(words: list[str], names: tuple[str, ...]) -> list[str]:
    """The values of ``--name value`` and ``--name=value`` for any of ``names``, in order."""
    values = []
    for i, w in enumerate(words):
        flag, eq, value = w.partition("=")
        if flag in names and eq:
            values.append(value)
        elif w in names and i + 1 < len(words):
            values.append(words[i + 1])
    return values


def writes(cmd: DocCommand) -> set[str]:
    """The paths a command writes: its output flags' values, ``cp``'s target, and ``lerobot-eval``'s
    default output folder."""
    if cmd.kind != "shell":
        return set()
    out: set[str] = set()
    lines = [line for text in _unrolled(runnable_text(cmd)) for line in re.split(r"\n|;|&&|\bdo\b", text)]
    for line in lines:
        try:
            words = shlex.split(line)
        except ValueError:  # a quote that the split above cut in two: words are enough here
            words = line.split()
        if not words:
            continue
        out.update(flag_values(words, WRITE_FLAGS))
        program = words[0].rsplit("/", 1)[-1]
        if program == "cp":
            out.add(words[-1])
        if program == "lerobot-eval" and not any(w.startswith("--output_dir") for w in words):
            out.add("outputs/eval")
        if program == "kdp-select":  # into the run it reads: the best link, and the selection by default
            for run in flag_values(words, ("--run",)):
                out.add(f"{run.rstrip('/')}/checkpoints/best")
                if not flag_values(words, ("--out",)):
                    out.add(f"{run.rstrip('/')}/selection")
    return out


def reads(cmd: DocCommand) -> set[str]:
    """Every other path of the repository's layout that the command names."""
    return {p for text in _unrolled(runnable_text(cmd)) for p in _PATH.findall(text)} - writes(cmd)


def _stem(path: str) -> tuple[str, bool]:
    """The path up to its first shell variable or glob, and whether it was cut there."""
    m = re.search(r"[$*?\[{]", path)
    return (path[: m.start()], True) if m else (path.rstrip("/"), False)


def overlaps(a: str, b: str) -> bool:
    """Whether two paths (either may hold ``$var`` or a glob) can name the same file or folder,
    one inside the other. Conservative: a false "yes" only costs a command run twice."""
    (sa, cut_a), (sb, cut_b) = _stem(a), _stem(b)
    short, long_, cut = (sa, sb, cut_a) if len(sa) <= len(sb) else (sb, sa, cut_b)
    if cut:
        return long_.startswith(short)
    return long_ == short or long_.startswith(short + "/")


def feeds(written: set[str], read: set[str]) -> bool:
    """Whether a command that writes ``written`` may write something of ``read``."""
    return any(overlaps(w, r) for w in written for r in read)


def prerequisites(cmds: list[DocCommand]) -> list[set[int]]:
    """For each command (in run order), the indices of every earlier command it needs: those that
    write a path it reads, and, transitively, what they need. A set-up needs the set-ups before it:
    they install into the one venv, so they must never run at once."""
    needs: list[set[int]] = []
    written = [writes(c) for c in cmds]
    read = [reads(c) for c in cmds]
    setups = [phase(c) == 0 for c in cmds]
    for j in range(len(cmds)):
        direct = {i for i in range(j) if feeds(written[i], read[j])}
        if setups[j]:
            direct |= {i for i in range(j) if setups[i]}
        needs.append(set().union(direct, *(needs[i] for i in direct)))
    return needs


#: Rough seconds a shrunk command takes on one core, for balancing the shards (from
#: ``pytest tests/test_docs_commands.py --durations=0``): most of it is starting Python and
#: importing LeRobot, so programs differ little; the tools that only read JSON take about a second.
COST_S = {"kdp-record": 15, "kdp-train": 12, "lerobot-train": 17, "lerobot-eval": 30, "kdp-benchmark": 15,
          "kdp-analyze": 15, "kdp-select": 20, "kdp-demo": 27, "cp": 1, "results_table.py": 1, "seed_summary.py": 1,
          "routing_mi.py": 1, "train_log_summary.py": 1, "bench_policy.py": 25}
DEFAULT_COST_S = 12


def cost(cmd: DocCommand) -> float:
    if cmd.kind != "shell":
        return DEFAULT_COST_S
    text = re.sub(r"^bash scripts/setup_venv\.sh && ", "", cmd.text)
    text = re.sub(r"^(for [^\n]*?\bdo\b\s*)+", "", text).strip()  # a loop: its body
    words = text.split()
    program = words[0].rsplit("/", 1)[-1]
    if program.startswith("python") and len(words) > 1:
        program = words[1].rsplit("/", 1)[-1]
    return COST_S.get(program, DEFAULT_COST_S)


#: How much :func:`shards` weighs the summed load of all shards against the largest one: the other
#: tests fill the workers around the shards, so a prerequisite run twice costs as much as an
#: unbalanced split (and a weight above 1 lets the search leave a balanced split that repeats more).
DUPLICATE_WEIGHT = 3.0


def shards(cmds: list[DocCommand], n: int) -> list[list[int]]:
    """Split the commands (in run order) into ``n`` lists of indices that can run in separate
    workspaces: each list holds everything its commands need, in run order, so a prerequisite can be
    in several lists. Each command is owned by one list, which then holds it and what it needs.
    Greedy start: the costliest remaining command (with what it needs) goes to the list where it
    adds the least time. Then a local search moves, for one command at a time, every command that
    needs it (and it) to another list while that lowers ``largest load + DUPLICATE_WEIGHT * summed
    load``: the greedy start splits chains that many commands read (a DAgger round's recordings)
    between the lists, and runs them twice. Deterministic: every xdist worker computes the same."""
    needs = prerequisites(cmds)
    costs = [cost(c) for c in cmds]
    closure = [needs[j] | {j} for j in range(len(cmds))]
    k_lists = max(1, n)
    owner = [-1] * len(cmds)
    members: list[set[int]] = [set() for _ in range(k_lists)]
    load = [0.0] * k_lists
    for j in sorted(range(len(cmds)), key=lambda j: -sum(costs[i] for i in closure[j])):
        if any(j in m for m in members):
            continue
        added = [sum(costs[i] for i in closure[j] - m) for m in members]
        k = min(range(k_lists), key=lambda k: (load[k] + added[k], k))
        members[k] |= closure[j]
        load[k] += added[k]
        owner[j] = k
    for j in range(len(cmds)):  # a prerequisite another command brought in: owned where it first ran
        if owner[j] < 0:
            owner[j] = next(k for k, m in enumerate(members) if j in m)
    # count[k][i]: the commands owned by list k that need i (or are i); list k holds i while it is > 0
    count = [[0] * len(cmds) for _ in range(k_lists)]
    load = [0.0] * k_lists
    for j, k in enumerate(owner):
        for i in closure[j]:
            load[k] += costs[i] if count[k][i] == 0 else 0.0
            count[k][i] += 1

    def move(j: int, to: int) -> None:
        k = owner[j]
        for i in closure[j]:
            count[k][i] -= 1
            load[k] -= costs[i] if count[k][i] == 0 else 0.0
            load[to] += costs[i] if count[to][i] == 0 else 0.0
            count[to][i] += 1
        owner[j] = to

    def objective() -> float:
        return max(load) + DUPLICATE_WEIGHT * sum(load)

    dependents = [[j for j in range(len(cmds)) if i in closure[j]] for i in range(len(cmds))]
    improved = k_lists > 1
    while improved:
        improved = False
        for group in dependents:
            for to in range(k_lists):
                before, old = objective(), [owner[j] for j in group]
                if all(k == to for k in old):
                    continue
                for j in group:
                    move(j, to)
                if objective() < before - 1e-9:
                    improved = True
                else:
                    for j, k in zip(group, old):
                        move(j, k)
    held = [sorted(i for i in range(len(cmds)) if count[k][i] > 0) for k in range(k_lists)]
    return [h for h in held if h]
