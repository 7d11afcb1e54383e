"""``make docs``: the "real output" blocks of README.md and docs/*.md, printed by the code.

Each block in the markdown sits between markers, and only the script writes what is inside::

    <!-- output: NAME -->
    ```
    $ prefeval ...
    ...
    ```
    <!-- /output -->

Every command is recorded once, in SESSIONS below, with the blocks it shows in. A session is
one folder (a new temporary one each run) in the embedded mode, nothing configured, as
``make demo`` runs: SQLite ``prefeval.db``, MLflow's ``mlflow.db`` and ``mlruns/``, jobs
in-process. Its steps run in order, in this process (``cli.main.main`` under click's test
runner: the same messages and exit codes as the ``prefeval`` command), so that the science is
imported once. The folder's paths are shown relative to it; ids, times and versions are what
the run printed. tests/cli/test_docs_blocks.py runs the same sessions and fails where a block
differs from them, modulo ``normalise``. A block whose text differs only there is left as it
is, so that running ``make docs`` again changes nothing.

    python -m tools.docs_blocks [--check]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import difflib
import json
import os
import re
import shlex
import shutil
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ("README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")))
MARKER = re.compile(
    r"^<!-- output: (?P<name>[a-z0-9-]+) -->\n(?P<body>.*?)^<!-- /output -->$", re.MULTILINE | re.DOTALL
)
EMBEDDED = {"PREFEVAL_DATABASE_URL": None, "PREFEVAL_BROKER_URL": None, "MLFLOW_TRACKING_URI": None}
"""Nothing configured: the settings a session runs on (the environment's are unset)."""


@dataclasses.dataclass(frozen=True)
class File:
    """A file the session writes; shown whole (its text, as a fenced ``lang`` block) in ``blocks``."""

    name: str
    text: str
    blocks: tuple[str, ...] = ()
    lang: str = ""


@dataclasses.dataclass(frozen=True)
class Cmd:
    """A command line as shown after ``$ ``: ``prefeval ...``, ``cat FILE``, ``echo TEXT > FILE``,
    ``cd DIR &&`` before one, ``| tail -N`` or ``| grep -E PATTERN`` after it, ``# ...`` a comment.
    ``blocks`` show the command and its output; ``output_only`` its output alone. ``status``:
    the exit code it must end with (a block never shows an accident); ``input``: its stdin."""

    line: str
    blocks: tuple[str, ...] = ()
    output_only: tuple[str, ...] = ()
    status: int = 0
    input: str | None = None
    capture: str | None = None
    """A variable (``$NAME`` in later curl lines) set to the output's first line: a token."""


@dataclasses.dataclass(frozen=True)
class Curl:
    """``curl -s [-X METHOD] localhost:8000/PATH [-H HEADER]... [-d BODY | --data-binary @FILE]``
    as shown, sent to the session's API app (``prefeval serve``'s, in this process); the answer
    is shown as curl prints it, with its status where that is an error (``   (422)``)."""

    line: str
    blocks: tuple[str, ...] = ()
    status: int = 200


Step = File | Cmd | Curl


@dataclasses.dataclass(frozen=True)
class Session:
    name: str
    steps: tuple[Step, ...]
    copy: tuple[str, ...] = ()
    """Paths of the repository the folder starts with (``examples``), or ``SRC:DEST``."""
    variables: tuple[tuple[str, str], ...] = ()
    """``$NAME``s of the curl lines, and the API's settings: ``PREFEVAL_ADMIN_TOKEN``."""


# --- what the docs show --------------------------------------------------------------------

PILOT_YAML = """\
name: pilot
description: the thesis sample, as a first study
environment: environment.yaml   # a path relative to this file, or the spec inline
reward_observability: full      # full | partial | unknown
"""

BAD_DEMOS = [
    {"participant": "P07", "trajectories": [{"actions": ["Up", "Down", "Right", "Left"]},
                                            {"actions": ["Down", "Up", "Jump", "Left"]}]},
    {"participant": "P08", "trajectories": [{"actions": ["Down", "Up"]}]},
]

COMPARERS_YAML = (
    "- {kind: optimal, participants: 5, demonstrations: 0, comparisons: 60}\n"
    "- {kind: thesis, name: thesis-15, participants: 5, demonstrations: 0, comparisons: 60, threshold: 15, "
    "prefer: [dime, quarter, nickel]}\n"
)

FEW_EPISODES_YAML = """\
solver: q_learning
q_learning: {episodes: 3}
"""

PARTIAL_YAML = """\
reward_observability: partial
known:
  quarter: {range: [20, 30]}   # they knew it lies there
  dime: true
  nickel: true                 # false: no information, and then the verdict is undefined
  stay_penalty: true
  terminal_reward: true
"""


STUDY_WEB_YAML = "name: pilot-web\nreward_observability: full\nenvironment:\n" + "".join(
    f"  {line}\n" for line in (ROOT / "examples/thesis/environment.yaml").read_text().splitlines()[1:]
)
"""The study of api.md: posted as YAML, the environment inline (the server reads no files)."""

PAIRS_YAML = """\
name: pairs-web
environment: environment.yaml
reward_observability: full
learner: comparisons
comparisons: {ensemble: 5, query_ties_first: true}
"""

_POST = "curl -s -X POST localhost:8000"
_SUBMIT = '-H "Authorization: Bearer $SUBMIT_TOKEN"'
_READ = '-H "Authorization: Bearer $READ_TOKEN"'


def _jsonl(*sets: dict) -> str:
    return "".join(json.dumps(s) + "\n" for s in sets)


def _set(participant: str, *actions: str, **metadata: str) -> dict:
    return {"participant": participant, "metadata": metadata, "trajectories": [{"actions": list(actions)}]}


WALKTHROUGH = ("readme-walkthrough", "cli-running-a-study")
SESSIONS: tuple[Session, ...] = (
    Session("demo", copy=("examples",), steps=(
        Cmd("cd demo && prefeval demo", output_only=("readme-demo",)),
        Cmd("cd .."),
        Cmd("cd demo && prefeval report thesis-sample --by condition --out report/ | tail -2",
            blocks=("cli-report-out",)),
        # A participant's earlier set sent again, after a later one: the set is not learned again.
        File("first.jsonl", _jsonl(_set("P", "Down", "Up", "Stay", "Stay"))),
        File("later.jsonl", _jsonl(_set("P", "Down", "Up", "Right", "Left"))),
        Cmd("prefeval submit thesis-sample first.jsonl"),
        Cmd("prefeval submit thesis-sample later.jsonl"),
        Cmd("prefeval submit thesis-sample first.jsonl   # P sent a later set since", blocks=("cli-resubmit",)),
    )),
    Session("pilot", copy=("examples/thesis/environment.yaml:environment.yaml",
                           "examples/thesis/participants.jsonl:participants.jsonl"), steps=(
        File("pilot.yaml", PILOT_YAML, blocks=("readme-pilot-yaml", "cli-pilot-yaml"), lang="yaml"),
        Cmd("prefeval db upgrade", blocks=WALKTHROUGH),
        Cmd("prefeval study create pilot.yaml", blocks=WALKTHROUGH),
        Cmd("prefeval submit pilot participants.jsonl --wait", blocks=WALKTHROUGH),
        Cmd("prefeval status pilot", blocks=("cli-running-a-study",)),
        Cmd("prefeval study show pilot", blocks=("cli-running-a-study",)),
        Cmd("prefeval results pilot --format csv --verdict adaptable", blocks=WALKTHROUGH),
        Cmd("prefeval report pilot --by condition", blocks=("cli-report",)),
        # Withdrawal and exclusion, last: they change the study.
        File("second.jsonl", _jsonl(_set("P04", "Up", "Down", "Right", "Left", condition="optimal"))),
        Cmd('prefeval participant exclude pilot P03-optimal --reason "test run"', blocks=("cli-withdrawal",)),
        Cmd('prefeval participant withdraw pilot P01-adaptable --reason "consent withdrawn"',
            blocks=("cli-withdrawal",)),
        Cmd('prefeval participant withdraw pilot P01-adaptable --reason "consent withdrawn"',
            blocks=("cli-withdrawal",)),
        Cmd("prefeval study archive pilot", blocks=("cli-withdrawal",)),
        Cmd("prefeval submit pilot second.jsonl", blocks=("cli-withdrawal",), status=1),
        Cmd("prefeval study archive pilot --undo", blocks=("cli-withdrawal",)),
        # The study as files, and back: into this database again, so under another name.
        Cmd("prefeval export pilot --out pilot-export", blocks=("cli-export",)),
        Cmd("prefeval import pilot-export", blocks=("cli-export",), status=1),
        Cmd("prefeval import pilot-export --as pilot-copy", blocks=("cli-export",)),
        Cmd("prefeval study delete pilot", blocks=("cli-withdrawal",), input="pilot\n"),
    )),
    Session("science", copy=("examples",), steps=(
        Cmd("prefeval solve --env examples/thesis/environment.yaml", blocks=("cli-solve",)),
        Cmd("prefeval solve --env examples/tabular/loops.json", blocks=("cli-solve",)),
        File("bad.json", json.dumps(BAD_DEMOS, indent=1) + "\n"),
        Cmd("prefeval evaluate --env examples/thesis/environment.yaml --demos bad.json",
            blocks=("cli-evaluate-refused",), status=1),
        Cmd("prefeval simulate --env examples/thesis/environment.yaml --teachers examples/thesis/teachers.yaml "
            "--seed 7 --out sim.jsonl", blocks=("cli-simulate",)),
        Cmd("prefeval evaluate --env examples/thesis/environment.yaml --demos sim.jsonl | grep -E '^(beta|verdicts)'",
            blocks=("cli-simulate",)),
        File("comparers.yaml", COMPARERS_YAML),
        Cmd("cat comparers.yaml", blocks=("cli-comparers",)),
        Cmd("prefeval simulate --env examples/thesis/environment.yaml --teachers comparers.yaml --seed 7 "
            "--out comparers.jsonl", blocks=("cli-comparers",)),
        Cmd('echo "learner: comparisons" > comparisons.yaml', blocks=("cli-comparers",)),
        Cmd("prefeval evaluate --env examples/thesis/environment.yaml --demos comparers.jsonl "
            "--config comparisons.yaml | tail -1", blocks=("cli-comparers",)),
        File("few-episodes.yaml", FEW_EPISODES_YAML),
        Cmd("cat few-episodes.yaml", blocks=("results-q-learning-refused",)),
        Cmd("prefeval solve --env examples/thesis/environment.yaml --config few-episodes.yaml",
            blocks=("results-q-learning-refused",), status=1),
        File("partial.yaml", PARTIAL_YAML, blocks=("results-partial-yaml",), lang="yaml"),
        Cmd("prefeval evaluate --env examples/thesis/environment.yaml --demos examples/thesis/participants.jsonl "
            "--config partial.yaml | grep -E 'could believe'", blocks=("results-partial-ranges",)),
    )),
    Session("api", variables=(("PREFEVAL_ADMIN_TOKEN", "change-me"),), steps=(
        Cmd("prefeval db upgrade"),
        File("study.yaml", STUDY_WEB_YAML),
        Cmd("cat study.yaml", blocks=("api-create-study",)),
        Curl('curl -s -X POST localhost:8000/studies -H "Authorization: Bearer $PREFEVAL_ADMIN_TOKEN" \\\n'
             '    -H "Content-Type: application/yaml" --data-binary @study.yaml', blocks=("api-create-study",),
             status=201),
        Cmd('prefeval token create pilot-web --scope submit --label "web app"', blocks=("api-walkthrough",),
            capture="SUBMIT_TOKEN"),
        Cmd("prefeval token create pilot-web --scope read", capture="READ_TOKEN"),
        Curl(f"{_POST}/studies/pilot-web/batches {_SUBMIT} \\\n"
             '    -H "Content-Type: application/json" \\\n'
             """    -d '{"participant": "W01", "metadata": {"condition": "A"}, "trajectories": [{"actions": """
             """["Down", "Up", "Right", "Left"]}]}'""", blocks=("api-walkthrough",), status=202),
        Curl(f"curl -s localhost:8000/jobs/1 {_SUBMIT}", blocks=("api-walkthrough",)),
        Curl(f"{_POST}/studies/pilot-web/batches {_SUBMIT} \\\n"
             """    -H "Content-Type: application/json" -d '{"participant": "W02", "trajectories": """
             """[{"actions": ["Down", "Jump", "Right", "Left"]}]}'""", blocks=("api-walkthrough",), status=422),
        Curl(f"curl -s localhost:8000/studies/pilot-web/results {_SUBMIT}", blocks=("api-walkthrough",), status=403),
        Curl(f"curl -s localhost:8000/studies/pilot-web/summary {_READ}", blocks=("api-walkthrough",)),
        Curl("curl -s localhost:8000/health", blocks=("api-walkthrough",)),
        Curl('curl -s localhost:8000/health -H "Authorization: Bearer $PREFEVAL_ADMIN_TOKEN"',
             blocks=("api-walkthrough",)),
        Curl(f'curl -s "localhost:8000/studies/pilot-web/report?by=%00" {_READ}', blocks=("api-parameters",),
             status=422),
    )),
    Session("pairs", copy=("examples/thesis/environment.yaml:environment.yaml",), steps=(
        File("pairs.yaml", PAIRS_YAML),
        Cmd("prefeval db upgrade"),
        Cmd("prefeval study create pairs.yaml"),
        Cmd("prefeval token create pairs-web --scope submit", capture="SUBMIT_TOKEN"),
        Curl(f"{_POST}/studies/pairs-web/batches {_SUBMIT} \\\n"
             """    -H "Content-Type: application/json" -d '{"participant": "W01", "comparisons": [\n"""
             """      {"a": {"actions": ["Up", "Down", "Right", "Left"]}, "b": {"actions": ["Down", "Up", "Stay", """
             """"Stay"]}, "preferred": "a"},\n"""
             """      {"a": {"actions": ["Down", "Up", "Stay", "Stay"]}, "b": {"actions": ["Down", "Up", "Right", """
             """"Left"]}, "preferred": "b"},\n"""
             """      {"a": {"actions": ["Up", "Down", "Right", "Left"]}, "b": {"actions": ["Right", "Left", "Up", """
             """"Down"]}, "preferred": "equal"}]}'""", blocks=("api-comparisons",), status=202),
        Curl(f"curl -s localhost:8000/jobs/1 {_SUBMIT}", blocks=("api-comparisons",)),
        Curl(f'curl -s "localhost:8000/studies/pairs-web/participants/W01/suggestions?n=2" {_SUBMIT}',
             blocks=("api-comparisons",)),
        Curl(f"{_POST}/studies/pairs-web/batches {_SUBMIT} \\\n"
             """    -H "Content-Type: application/json" -d '{"participant": "W02", "comparisons": [{"a": {"actions": """
             """["Up", "Down", "Right", "Left"]}, "b": {"actions": ["Down", "Fly", "Stay", "Stay"]}, """
             """"preferred": "a"}]}'""", blocks=("api-comparisons",), status=422),
        Cmd("prefeval suggest pairs-web W01 --n 3", blocks=("cli-suggest",)),
        Cmd("prefeval suggest pairs-web W09 --n 3", blocks=("cli-suggest",)),
    )),
)


# --- running them --------------------------------------------------------------------------


@dataclasses.dataclass
class _Folder:
    root: Path
    cwd: Path
    variables: dict[str, str]
    stack: contextlib.ExitStack
    client: object | None = None

    def relative(self, text: str) -> str:
        """Paths shown relative to where the command ran, else to the session's folder, else to
        the repository (prefeval's own files), so that no machine's path is shown."""
        for base in (self.cwd, self.root, ROOT):
            for form in {str(base), str(base.resolve())}:
                text = text.replace(form + os.sep, "").replace(form, ".")
        return text


def _filters(tokens: list[str]) -> tuple[list[str], list[tuple[str, str]]]:
    """``prefeval ... | tail -N | grep -E P``: the command and its filters."""
    parts: list[list[str]] = [[]]
    for token in tokens:
        if token == "|":
            parts.append([])
        else:
            parts[-1].append(token)
    filters: list[tuple[str, str]] = []
    for part in parts[1:]:
        if part[:1] == ["tail"] and len(part) == 2 and part[1].startswith("-"):
            filters.append(("tail", part[1][1:]))
        elif part[:2] == ["grep", "-E"] and len(part) == 3:
            filters.append(("grep", part[2]))
        else:
            raise ValueError(f"docs_blocks: unsupported filter {' '.join(part)!r}")
    return parts[0], filters


def _filtered(text: str, filters: list[tuple[str, str]]) -> str:
    lines = text.splitlines()
    for kind, arg in filters:
        lines = lines[-int(arg):] if kind == "tail" else [line for line in lines if re.search(arg, line)]
    return "".join(line + "\n" for line in lines)


def _prefeval(args: list[str], stdin: str | None) -> tuple[int, str]:
    """``prefeval ARGS`` as the entry point runs it, in this process: stdout and stderr as a
    terminal interleaves them, and the exit code."""
    from click.testing import CliRunner

    from cli.main import main

    runner = CliRunner()
    argv = sys.argv
    with runner.isolation(input=stdin, env=EMBEDDED) as (_stdout, _stderr, output):
        sys.argv = ["prefeval", *args]
        code = 0
        try:
            main()
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        finally:
            sys.argv = argv
            sys.stdout.flush()
            sys.stderr.flush()
        return code, output.getvalue().decode()


def _run(command: Cmd, folder: _Folder) -> str:
    """The command's output as a terminal shows it (paths relative), after checking its exit code."""
    tokens = shlex.split(command.line, comments=True)
    while tokens[:1] == ["cd"]:
        folder.cwd = (folder.cwd / tokens[1]).resolve()
        tokens = tokens[3:] if tokens[2:3] == ["&&"] else tokens[2:]
    if not tokens:
        return ""
    args, filters = _filters(tokens)
    if args[0] == "cat":
        code, text = 0, (folder.cwd / args[1]).read_text()
    elif args[0] == "echo" and args[-2:-1] == [">"]:
        (folder.cwd / args[-1]).write_text(" ".join(args[1:-2]) + "\n")
        code, text = 0, ""
    elif args[0] == "prefeval":
        previous = Path.cwd()
        os.chdir(folder.cwd)
        try:
            code, text = _prefeval(args[1:], command.input)
        finally:
            os.chdir(previous)
    else:
        raise ValueError(f"docs_blocks: unsupported command {command.line!r}")
    if code != command.status:
        raise RuntimeError(
            f"docs_blocks: {command.line!r} exited with {code}, not {command.status}:\n{folder.relative(text)}"
        )
    if command.capture:
        folder.variables[command.capture] = text.splitlines()[0]
    return _filtered(_shown(folder.relative(text)), filters)


def _client(folder: _Folder):
    """The API of ``prefeval serve`` run in the session's folder (the embedded mode: a
    submitted job runs in the API's process after the answer), started at its first curl."""
    if folder.client is None:
        from fastapi.testclient import TestClient

        from service.api import create_app
        from service.settings import Settings

        environ = {k: v for k, v in os.environ.items() if k not in EMBEDDED}
        environ |= {k: v for k, v in folder.variables.items() if k.startswith("PREFEVAL_")}
        app = create_app(Settings.from_env(environ, cwd=folder.cwd))
        folder.client = folder.stack.enter_context(TestClient(app, base_url="http://localhost:8000"))
    return folder.client


def _curl(command: Curl, folder: _Folder) -> str:
    tokens = shlex.split(command.line.replace("\\\n", " "))
    tokens = [re.sub(r"\$(\w+)", lambda m: folder.variables[m[1]], t) for t in tokens]
    if tokens[:2] != ["curl", "-s"]:
        raise ValueError(f"docs_blocks: not a curl line: {command.line!r}")
    method, url, headers, body = None, None, {}, None
    words = iter(tokens[2:])
    for word in words:
        if word == "-X":
            method = next(words)
        elif word == "-H":
            key, _, value = next(words).partition(": ")
            headers[key] = value
        elif word == "-d":
            body = next(words).encode()
        elif word == "--data-binary":
            body = (folder.cwd / next(words).removeprefix("@")).read_bytes()
        elif url is None and not word.startswith("-"):
            url = word.removeprefix("localhost:8000")
        else:
            raise ValueError(f"docs_blocks: unsupported curl option {word!r} in {command.line!r}")
    method = method or ("POST" if body is not None else "GET")
    response = _client(folder).request(method, url, headers=headers, content=body)
    if response.status_code != command.status:
        raise RuntimeError(f"docs_blocks: {command.line!r} answered {response.status_code}, not "
                           f"{command.status}: {response.text}")
    shown = f"   ({response.status_code})" if response.status_code >= 400 else ""
    return _shown(folder.relative(response.text)) + shown + "\n"


def _shown(text: str) -> str:
    """What the docs show of a token (``pfv_…``: never a secret, however short-lived)."""
    return re.sub(r"\bpfv_[A-Za-z0-9_-]+", "pfv_…", text)


@contextlib.contextmanager
def _mlflow_template() -> Iterator[Path]:
    """One MLflow store at its schema's head, copied into each session's folder as the
    ``mlflow.db`` it would create itself (MLflow's ~50 migrations take seconds each time)."""
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")  # as the CLI: no migration log lines
    from mlflow.tracking import MlflowClient

    with tempfile.TemporaryDirectory(prefix="prefeval-docs-mlflow-") as folder:
        path = Path(folder) / "mlflow.db"
        MlflowClient(tracking_uri=f"sqlite:///{path}").search_experiments()
        yield path


def _start(session: Session, root: Path, mlflow: Path, stack: contextlib.ExitStack) -> _Folder:
    root.mkdir(parents=True)
    for entry in session.copy:
        source, _, dest = entry.partition(":")
        target = root / (dest or source)
        target.parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if (ROOT / source).is_dir() else shutil.copyfile)(ROOT / source, target)
    folders = {root} | {(root / c.line.split()[1]) for c in session.steps
                        if isinstance(c, Cmd) and c.line.startswith("cd ") and c.line.split()[1] != ".."}
    for folder in folders:
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(mlflow, folder / "mlflow.db")
    return _Folder(root=root, cwd=root, variables=dict(session.variables), stack=stack)


def generate(workdir: Path, sessions: Sequence[Session] = SESSIONS) -> dict[str, str]:
    """Every block's text (inside its fence), running the sessions in folders under ``workdir``."""
    blocks: dict[str, list[str]] = {}
    langs = block_langs(sessions)
    with _mlflow_template() as mlflow:
        for session in sessions:
            with contextlib.ExitStack() as stack:
                folder = _start(session, workdir / session.name, mlflow, stack)
                for step in session.steps:
                    if isinstance(step, File):
                        (folder.cwd / step.name).write_text(step.text)
                        for name in step.blocks:
                            blocks.setdefault(name, []).append(step.text)
                        continue
                    text = _curl(step, folder) if isinstance(step, Curl) else _run(step, folder)
                    for name in step.blocks:
                        blocks.setdefault(name, []).append(f"$ {step.line}\n{text}")
                    for name in getattr(step, "output_only", ()):
                        blocks.setdefault(name, []).append(text)
    return {name: f"```{langs[name]}\n{''.join(parts)}```\n" for name, parts in blocks.items()}


def block_langs(sessions: Sequence[Session] = SESSIONS) -> dict[str, str]:
    langs: dict[str, str] = {}
    for session in sessions:
        for step in session.steps:
            names = step.blocks + getattr(step, "output_only", ())
            for name in names:
                langs.setdefault(name, step.lang if isinstance(step, File) else "")
    return langs


# --- comparing and writing -----------------------------------------------------------------

NORMAL_FORMS = (
    (re.compile(r"\b[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}\b"), "<uuid>"),
    (re.compile(r"\b[0-9a-f]{32}\b"), "<run id>"),
    (re.compile(r"\d{4}-\d\d-\d\d[T ]\d\d:\d\d:\d\d(\.\d+)?(\+00:00|Z)?"), "<time>"),
    (re.compile(r"\b\d{4}-\d\d-\d\d\b"), "<date>"),
    (re.compile(r"\b\d+(\.\d+)? ?(ms|s|min|h|seconds?|minutes?|hours?)\b(?= |,|\)|;|$)", re.MULTILINE), "<duration>"),
    (re.compile(r"\bprefeval \d+\.\d+[\w.+-]*"), "prefeval <version>"),
)
"""What may differ between two runs of the same code: ids (batches, MLflow runs), times and
dates, durations, prefeval's version. Nothing else is normalised but full-precision floats."""

FULL_PRECISION = re.compile(r"(?<![\w.])-?\d+\.\d{9,}(e-?\d+)?\b")
"""A float printed with every digit (a learned value in a CSV cell): compared to 6 significant
digits, since another CPU's BLAS may change the last few; the tables' 3-decimal α are exact."""


def normalise(text: str) -> str:
    for pattern, replacement in NORMAL_FORMS:
        text = pattern.sub(replacement, text)
    return FULL_PRECISION.sub(lambda m: f"{float(m[0]):.6g}", text)


def blocks_in(text: str) -> dict[str, str]:
    """The blocks of one markdown file: name → the text between its markers."""
    found: dict[str, str] = {}
    for match in MARKER.finditer(text):
        if match["name"] in found:
            raise ValueError(f"block {match['name']!r} appears twice")
        found[match["name"]] = match["body"]
    return found


def documented() -> dict[str, tuple[str, str]]:
    """Every block of README.md and docs/*.md: name → (file, text)."""
    out: dict[str, tuple[str, str]] = {}
    for doc in DOCS:
        for name, body in blocks_in((ROOT / doc).read_text()).items():
            if name in out:
                raise ValueError(f"block {name!r} is in both {out[name][0]} and {doc}")
            out[name] = (doc, body)
    return out


def difference(doc: str, name: str, body: str, printed: str) -> str:
    """A block as documented against as printed now, modulo ``normalise``: their diff, or ""."""
    if normalise(body) == normalise(printed):
        return ""
    return "\n".join(difflib.unified_diff(
        normalise(body).splitlines(), normalise(printed).splitlines(), f"{doc} ({name})", "printed now", lineterm=""
    ))


def differences(generated: dict[str, str]) -> list[str]:
    """Each block that is not what the code prints now, as a diff; each marker without a
    session step and each generated block without a marker."""
    problems = []
    docs = documented()
    for name in sorted(set(generated) - set(docs)):
        problems.append(f"block {name!r} has no '<!-- output: {name} -->' marker in README.md or docs/")
    for name, (doc, body) in sorted(docs.items()):
        if name not in generated:
            problems.append(f"{doc}: block {name!r} is produced by no step of tools/docs_blocks.py")
        elif diff := difference(doc, name, body, generated[name]):
            problems.append(diff)
    return problems


def write(generated: dict[str, str]) -> list[str]:
    """Write each changed block into its file; the names of those written."""
    changed = []
    for doc in DOCS:
        path = ROOT / doc
        text = path.read_text()

        def replace(match: re.Match[str]) -> str:
            new = generated.get(match["name"])
            if new is None or normalise(new) == normalise(match["body"]):
                return match.group(0)
            changed.append(match["name"])
            return f"<!-- output: {match['name']} -->\n{new}<!-- /output -->"

        updated = MARKER.sub(replace, text)
        if updated != text:
            path.write_text(updated)
    return changed


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.docs_blocks", description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 where a block differs")
    options = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="prefeval-docs-") as workdir:
        generated = generate(Path(workdir))
    if options.check:
        problems = differences(generated)
        for problem in problems:
            print(problem, file=sys.stderr)
        return 1 if problems else 0
    missing = sorted(set(generated) - set(documented()))
    changed = write(generated)
    print(f"{len(generated)} block(s); rewritten: {', '.join(changed) or 'none'}")
    for name in missing:
        print(f"warning: no '<!-- output: {name} -->' marker for block {name}", file=sys.stderr)
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
