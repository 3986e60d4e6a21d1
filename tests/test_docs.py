"""The manual: the book in docs/ builds without a warning (mkdocs.yml, strict), the files it
names exist, and every command that it and the README show is run by a test or a benchmark, or
says why it is not.

The convention. Every fenced block in README.md and docs/**/*.md names its language (``text`` for
a tree, a diagram or output). A block of commands (``bash``, ``sh``, ``shell``, ``console``,
``zsh``) has, on the line just before its opening fence, one of

    <!-- run by: RUNNER, RUNNER ... -->
    <!-- not run here: REASON -->

where a RUNNER is

    tests/<file>.py::<name>   a test function (``test_*``) or a pytest fixture of that file
    benchmarks/<file>.py      a benchmark script
    .ci/run                   the CI entry point
    Makefile:<target>         a make target that a test, a benchmark or .ci/run runs

and each command of a "run by" block must be mentioned by one of its runners: an app by its
module (``fillsense.train`` or ``fillsense.apps.train``: run_cli's or a subprocess's argument,
or an import), ``make <target>`` by the target, a script by its file name, any other program by
its name. A test function's mentions include those of the fixtures and helpers of its file and
of conftest.py that it names, and the modules of the names it imports. A wrong or stale
reference fails; so does a block with no mark. A "not run here" reason says why in words a
reader can check (a GPU, a cluster, hours of training) and, where one exists, which test or
benchmark runs the nearest thing.
"""

from __future__ import annotations

import ast
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
COMMAND_LANGS = {"bash", "sh", "shell", "console", "zsh"}
FENCE = re.compile(r"^\s*(?P<fence>`{3,}|~{3,})(?P<lang>[^`\s]*)\s*$")
MARK = re.compile(r"^\s*<!--\s*(?P<kind>run by|not run here):(?P<what>.*?)-->\s*$")
MODULE = re.compile(r"[A-Za-z_]\w*(\.\w+)*")


def documents() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]


@dataclass
class Block:
    path: Path
    line: int  # of the opening fence, 1-based
    lang: str
    mark: str  # the line before the fence
    body: list[str]

    def where(self) -> str:
        return f"{self.path.relative_to(REPO)}:{self.line}"


def fenced_blocks(text: str, path: Path) -> list[Block]:
    lines = text.splitlines()
    out, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, start = m["fence"], i
        closing = re.compile(rf"^\s*{re.escape(fence[0])}{{{len(fence)},}}\s*$")
        i += 1
        while i < len(lines) and not closing.match(lines[i]):
            i += 1
        mark = lines[start - 1] if start else ""
        out.append(Block(path, start + 1, m["lang"], mark, lines[start + 1 : i]))
        i += 1
    return out


def commands(block: Block) -> list[list[str]]:
    """The block's commands as word lists: continuation lines joined, comments, shell loop
    keywords and variable assignments left out; in a console block only the ``$ `` lines."""
    lines = block.body
    if block.lang == "console":
        lines = [ln.strip()[2:] for ln in lines if ln.strip().startswith("$ ")]
    logical, part = [], ""
    for ln in lines:
        if ln.rstrip().endswith("\\"):
            part += ln.rstrip()[:-1] + " "
            continue
        logical.append(part + ln)
        part = ""
    out = []
    for cmd in logical:
        lexer = shlex.shlex(cmd, posix=True, punctuation_chars=";&|")
        lexer.whitespace_split = True  # a word is what the shell takes for one: a path, a=b
        pieces = [[]]
        for word in lexer:  # comments are left out
            if word in {";", "&", "&&", "|", "||"}:
                pieces.append([])
            else:
                pieces[-1].append(word)
        for words in pieces:
            while words and (words[0] in {"do", "then", "time"} or re.match(r"^\w+=", words[0])):
                words = words[1:]
            if words and words[0] not in {"for", "done", "fi", "if", "while", "else"}:
                out.append(words)
    return out


def canonical(module: str) -> str:
    """An app is one program whichever way it is named: fillsense.apps.train, fillsense.train."""
    return re.sub(r"^fillsense\.apps\.", "fillsense.", module)


def program(words: list[str]) -> tuple[str, str]:
    head = Path(words[0]).name
    if re.fullmatch(r"python[\d.]*", head):
        if "-m" in words:
            return ("module", canonical(words[words.index("-m") + 1]))
        script = next(w for w in words[1:] if w.endswith(".py"))
        return ("script", Path(script).name)
    if head == "make":
        targets = [w for w in words[1:] if not w.startswith("-") and "=" not in w]
        return ("make", targets[0] if targets else "")
    if head.startswith("fillsense-"):
        return ("module", "fillsense." + head.removeprefix("fillsense-").replace("-", "_"))
    if head.endswith(".py"):
        return ("script", head)
    return ("program", head)


# What a runner mentions: ("module", m), ("make", target), ("script", name), ("program", name).


def shell_mentions(text: str) -> set[tuple[str, str]]:
    found = {("module", canonical(m)) for m in re.findall(r"-m\s+([\w.]+)", text)}
    found |= {("make", t) for t in re.findall(r"\bmake\s+(?:-\S+\s+|\w+=\S*\s+)*([\w-]+)", text)}
    found |= {("script", Path(s).name) for s in re.findall(r"[\w./-]+\.py\b", text)}
    return found


def python_mentions(nodes: list[ast.AST]) -> set[tuple[str, str]]:
    found: set[tuple[str, str]] = set()
    for node in nodes:
        for sub in ast.walk(node):
            if isinstance(sub, ast.Constant) and isinstance(sub.value, str):
                s = sub.value
                found.add(("program", s))
                if MODULE.fullmatch(s):
                    found.add(("module", canonical(s)))
                if s.endswith(".py"):
                    found.add(("script", Path(s).name))
                if "make " in s or "-m " in s:  # a command line in one string
                    found |= shell_mentions(s)
            elif isinstance(sub, ast.List | ast.Tuple):
                words = [e.value for e in sub.elts if isinstance(e, ast.Constant)]
                if "make" in words:
                    found |= {("make", w) for w in words if isinstance(w, str) and w != "make"}
            elif isinstance(sub, ast.ImportFrom) and sub.module:
                found.add(("module", canonical(sub.module)))
            elif isinstance(sub, ast.Import):
                found |= {("module", canonical(a.name)) for a in sub.names}
    return found


@dataclass
class Module:
    tree: ast.Module
    functions: dict[str, ast.FunctionDef]
    imports: dict[str, str]  # a top-level imported name -> the module it comes from


@cache
def parsed(path: Path) -> Module:
    tree = ast.parse(path.read_text(), filename=str(path))
    functions = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}
    imports = {}
    for n in tree.body:
        if isinstance(n, ast.ImportFrom) and n.module:
            imports |= {a.asname or a.name: n.module for a in n.names}
        elif isinstance(n, ast.Import):
            imports |= {a.asname or a.name.split(".")[0]: a.name for a in n.names}
    return Module(tree, functions, imports)


def is_fixture(fn: ast.FunctionDef) -> bool:
    return any("fixture" in ast.unparse(d) for d in fn.decorator_list)


def function_mentions(path: Path, name: str) -> set[tuple[str, str]]:
    """What a test function mentions, with the functions and fixtures it names (its file's
    and conftest.py's, transitively) and the modules of the names it imports."""
    scopes = [parsed(path), parsed(REPO / "tests" / "conftest.py")]
    seen, todo, nodes, found = set(), [(scopes[0], name)], [], set()
    while todo:
        scope, fname = todo.pop()
        if (id(scope), fname) in seen:
            continue
        seen.add((id(scope), fname))
        fn = scope.functions[fname]
        nodes.append(fn)
        names = {n.id for n in ast.walk(fn) if isinstance(n, ast.Name)}
        names |= {a.arg for a in ast.walk(fn) if isinstance(a, ast.arg)}
        for n in names:
            for s in (scope, *scopes):
                if n in s.functions:
                    todo.append((s, n))
                    break
                if n in s.imports:
                    found.add(("module", canonical(s.imports[n])))
                    break
    return found | python_mentions(nodes)


def makefile_targets() -> dict[str, str]:
    """Each target of the Makefile and its recipe's text."""
    targets, current = {}, None
    for ln in (REPO / "Makefile").read_text().splitlines():
        if m := re.match(r"^([\w-]+):", ln):
            current = m[1]
            targets[current] = ""
        elif ln.startswith("\t") and current:
            targets[current] += ln + "\n"
        else:
            current = None
    return targets


@cache
def runs_make(target: str) -> bool:
    """Whether a test, a benchmark or .ci/run runs ``make <target>``."""
    files = [*(REPO / "tests").glob("*.py"), *(REPO / "benchmarks").glob("*.py")]
    files.remove(Path(__file__).resolve())  # this file's examples run nothing
    if any(("make", target) in python_mentions([parsed(f).tree]) for f in files):
        return True
    return ("make", target) in shell_mentions((REPO / ".ci" / "run").read_text())


def runner_mentions(ref: str) -> set[tuple[str, str]]:
    """What a runner mentions; an AssertionError naming the runner where it is not one."""
    if ref.startswith("Makefile:"):
        target = ref.removeprefix("Makefile:")
        recipes = makefile_targets()
        assert target in recipes, f"{ref}: no such make target"
        assert runs_make(target), f"{ref}: no test, benchmark or .ci/run runs make {target}"
        return shell_mentions(recipes[target]) | {("make", target)}
    if ref == ".ci/run":
        return shell_mentions((REPO / ".ci" / "run").read_text())
    file, _, name = ref.partition("::")
    path = REPO / file
    assert path.is_file(), f"{ref}: no such file"
    if file.startswith("benchmarks/") and not name:
        return python_mentions([parsed(path).tree]) | {("script", path.name)}
    assert file.startswith("tests/") and name, (
        f"{ref}: a runner is tests/<file>.py::<test or fixture>, benchmarks/<file>.py, "
        ".ci/run or Makefile:<target>"
    )
    fn = parsed(path).functions.get(name)
    assert fn is not None, f"{ref}: no function {name} in {file}"
    assert name.startswith("test_") or is_fixture(fn), f"{ref}: neither a test nor a fixture"
    return function_mentions(path, name)


def problems(blocks: list[Block]) -> list[str]:
    """What is wrong with the blocks' marks, one line each; empty when all is well."""
    found = []
    for b in blocks:
        if not b.lang:
            found.append(f"{b.where()}: a fenced block without a language (text, bash, ...)")
            continue
        if b.lang not in COMMAND_LANGS:
            continue
        m = MARK.match(b.mark)
        if not m:
            found.append(
                f"{b.where()}: a {b.lang} block without <!-- run by: ... --> or "
                "<!-- not run here: reason --> on the line before its fence"
            )
            continue
        what = m["what"].strip()
        if m["kind"] == "not run here":
            if not what:
                found.append(f"{b.where()}: 'not run here' without a reason")
            continue
        refs = [r.strip() for r in what.split(",") if r.strip()]
        mentioned: set[tuple[str, str]] = set()
        for ref in refs:
            try:
                mentioned |= runner_mentions(ref)
            except AssertionError as e:
                found.append(f"{b.where()}: {e}")
        for words in commands(b):
            prog = program(words)
            if prog not in mentioned:
                found.append(
                    f"{b.where()}: `{' '.join(words)[:60]}`: none of {refs} runs {prog[1]!r}"
                )
    return found


def test_every_shown_command_is_run_or_says_why_not():
    blocks = [b for p in documents() for b in fenced_blocks(p.read_text(), p)]
    assert sum(b.lang in COMMAND_LANGS for b in blocks) >= 10  # the parser sees the blocks
    assert problems(blocks) == []


def test_a_wrong_or_missing_mark_is_caught():
    md = REPO / "docs" / "example.md"

    def check(text: str) -> list[str]:
        return problems(fenced_blocks(text, md))

    train = "```bash\n.venv/bin/python -m fillsense.train strategy=tactile\n```\n"
    good = "tests/test_strategies.py::test_unimodal_strategies_end_to_end"
    assert check(f"<!-- run by: {good} -->\n{train}") == []
    assert check(f"<!-- not run here: needs a GPU -->\n{train}") == []
    # a test that runs another app, a test that does not exist, no mark, no reason
    (wrong,) = check(f"<!-- run by: tests/test_inspect.py::test_tiny_dataset_cli -->\n{train}")
    assert "'fillsense.train'" in wrong
    gone = check(f"<!-- run by: tests/test_strategies.py::test_gone -->\n{train}")
    assert "no function test_gone" in gone[0]
    assert "without <!-- run by" in check(train)[0]
    assert "without a reason" in check(f"<!-- not run here: -->\n{train}")[0]
    assert "without a language" in check("```\nmake demo\n```\n")[0]
    # make targets: run by the benchmark that runs them; a recipe's apps through Makefile:demo
    demo = "```bash\nmake demo\n.venv/bin/python -m fillsense.report outputs/sweeps/demo\n```\n"
    assert check(f"<!-- run by: benchmarks/bench_demo.py, Makefile:demo -->\n{demo}") == []
    lint = check("<!-- run by: Makefile:lint -->\n```bash\nmake lint\n```\n")
    assert "no test, benchmark or .ci/run runs make lint" in lint[0]


def test_the_book_builds_without_a_warning(tmp_path):
    """``mkdocs build --strict`` (mkdocs.yml: a page missing from nav, a broken link or anchor
    is a warning, and strict makes a warning fail the build)."""
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)],
        cwd=REPO,
        env=os.environ | {"NO_MKDOCS_2_WARNING": "1"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0 and "WARNING" not in out, out[-3000:]
    assert (tmp_path / "measurements" / "index.html").is_file()


def test_the_readmes_links_point_at_files():
    """The README is not part of the book, so mkdocs does not check its links: its relative
    links must name files of the repository."""
    text = (REPO / "README.md").read_text()
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    local = [link.split("#")[0] for link in links if not re.match(r"^(https?:|mailto:|#)", link)]
    assert local, "the README links into docs/"
    assert [link for link in local if not (REPO / link).exists()] == []


def test_the_files_the_docs_name_exist():
    """A path in backticks (``tests/test_x.py::test_y``, ``benchmarks/bench_x.py``,
    ``fillsense/<package>/<module>.py``) names a file that is there, and a test by a name it
    has: code that moves takes its references along."""
    named = set()
    for path in documents():
        named |= set(
            re.findall(
                r"`((?:tests|benchmarks|fillsense)/[\w/]+\.py)(?:::(\w+))?", path.read_text()
            )
        )
    assert len(named) >= 10
    gone = []
    for file, name in sorted(named):
        where = REPO / "src" / file if file.startswith("fillsense/") else REPO / file
        if not where.is_file():
            gone.append(file)
        elif name and name not in parsed(where).functions:
            gone.append(f"{file}::{name}")
    assert gone == []
