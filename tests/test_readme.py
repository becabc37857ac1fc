"""The front door cannot rot: every shell command and Python snippet of README.md runs, and every relative link of
README.md and docs/*.md resolves (its #anchor too, when it points into a Markdown page).

A ```bash or ```python block of README.md runs as written unless an HTML comment right before it,

    <!-- test:
    simeval nuscenes --model joint --limit 8 --open-loop-only
    -->

gives a quick variant for each of its commands, line for line: the same subcommand, so the same code path, on less
work (`{dataroot}` and `{mini_dataroot}` name the session's v1.0-trainval and v1.0-mini dataroots); the command as
written must still parse, so a renamed option fails here. `simeval` commands run in-process through
`simeval.app.cli.main` in a scratch folder, with the session's small dataset as the embedded default and the tiny
training profile in place, so a learned model trains in seconds. The two set-up commands are not run: they are
checked to be `.ci/run`'s test command and its install with the main command, which runs (by its quick variant)
among the usage commands. A Python block whose first line is `# NAME.py` is also written to the scratch folder as
NAME.py, so the commands after it can import it."""
from __future__ import annotations

import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import VERSION, trained_from_the_cli

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SETUP_PREFIX = "python3 -m venv"
FENCE = re.compile(r"^```(\w*)\s*$")
PLACEHOLDERS = {"dataroot": "small_dataroot", "mini_dataroot": "mini_dataroot"}
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


@dataclass(frozen=True)
class Snippet:
    """One runnable unit of README.md: a shell command or a Python block, at its README line."""

    kind: str  # "bash" or "python"
    line: int  # 1-based README line of the command (bash) or of the block's first line (python)
    text: str  # what runs: the quick variant when the README gives one
    written: str  # what the README shows

    @property
    def id(self) -> str:
        return f"README.md:{self.line}"


def readme_blocks(text: str) -> list[tuple[str, int, list[str], list[str] | None]]:
    """(language, first line number, lines, quick-variant lines or None) of every fenced block."""
    lines = text.splitlines()
    blocks, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start, j = i, i + 1
        while not lines[j].startswith("```"):
            j += 1
        variant = None
        if start > 0 and lines[start - 1].strip() == "-->":
            k = start - 1
            while not lines[k].startswith("<!-- test:"):
                k -= 1
            variant = [ln for ln in lines[k + 1:start - 1] if ln.strip()]
        blocks.append((m.group(1), start + 2, lines[start + 1:j], variant))
        i = j + 1
    return blocks


def snippets(text: str) -> list[Snippet]:
    out = []
    for lang, first, lines, variant in readme_blocks(text):
        if lang == "python":
            code = "\n".join(lines) + "\n"
            assert variant is None, f"README.md:{first}: a Python block runs as written"
            out.append(Snippet("python", first, code, code))
        elif lang == "bash":
            commands = [(first + n, ln.strip()) for n, ln in enumerate(lines)
                        if ln.strip() and not ln.lstrip().startswith("#")]
            if variant is not None:
                assert len(variant) == len(commands), f"README.md:{first}: one quick variant per command"
            for n, (line, command) in enumerate(commands):
                out.append(Snippet("bash", line, variant[n].strip() if variant else command, command))
    return out


def module_files(text: str) -> dict[str, str]:
    """NAME.py -> code of every Python block that starts with the comment `# NAME.py`."""
    files = {}
    for s in snippets(text):
        first = s.text.splitlines()[0]
        if s.kind == "python" and re.fullmatch(r"# [\w.]+\.py", first):
            files[first[2:]] = s.text
    return files


TEXT = README.read_text(encoding="utf-8")
SNIPPETS = snippets(TEXT)
SETUP = [s for s in SNIPPETS if s.kind == "bash" and s.written.startswith(SETUP_PREFIX)]
RUNNABLE = [s for s in SNIPPETS if s not in SETUP]


def test_the_readme_has_what_it_must():
    assert len(TEXT.splitlines()) <= 210, "README.md is the front door: move details into docs/"
    assert len(SETUP) == 2 and any(s.kind == "python" for s in RUNNABLE) and len(RUNNABLE) >= 10


def test_the_setup_commands_are_the_ones_ci_runs():
    """The test command is `.ci/run`'s TEST_CMD verbatim; the main command is its install without the test extra
    and without compiling every installed module up front (`--no-compile`: Python compiles the ones simeval imports
    when it first does), then `simeval nuscenes --model joint` (run below, by its quick variant)."""
    ci = (ROOT / ".ci" / "run").read_text()
    test_cmd = re.search(r'^TEST_CMD="(.*)"$', ci, re.M).group(1)
    install, _, pytest_cmd = test_cmd.rpartition(" && ")
    assert pytest_cmd == "python -m pytest -q"
    main_install = install.replace("pip install -e '.[test]'", "pip install --no-compile -e .").replace(
        "pip install torch", "pip install --no-compile torch")
    assert [s.written for s in SETUP] == [f"{main_install} && simeval nuscenes --model joint", test_cmd]
    main_run = [s for s in RUNNABLE if s.written.split("#")[0].split() == ["simeval", "nuscenes", "--model", "joint"]]
    assert main_run, "the main command is among the README's usage commands, so it is run"


@pytest.fixture(scope="module")
def readme_home(small_dataroot, tmp_path_factory):
    """A cache folder whose embedded default dataset is the session's small dataroot, with the tiny training
    profile in place (the tiny joint, image and text checkpoints trained there by `simeval train`), and a scratch
    folder holding the README's module files; yields that folder."""
    from scenarios.embedded import _DONE_MARKER, embedded_root

    with pytest.MonkeyPatch.context() as m:
        m.setenv("SIMEVAL_HOME", str(tmp_path_factory.mktemp("readme-home")))
        root = embedded_root()
        root.mkdir(parents=True)
        for child in Path(small_dataroot).iterdir():
            (root / child.name).symlink_to(child)
        (root / _DONE_MARKER).write_text("ok\n")
        with trained_from_the_cli(small_dataroot, ["--model", "joint"]) as argv:
            assert argv[-1] == VERSION
            work = tmp_path_factory.mktemp("readme-work")
            files = module_files(TEXT)
            for name, code in files.items():
                (work / name).write_text(code)
            yield work
            for name in files:  # imported by the commands through PYTHONPATH=.
                sys.modules.pop(name.removesuffix(".py"), None)


def run_command(command: str, work: Path, request, monkeypatch, capsys) -> None:
    from simeval.app.cli import main

    for name in ("dataroot", "mini_dataroot"):  # the session's datasets, named as the fixtures that make them
        if "{%s}" % name in command:
            command = command.replace("{%s}" % name, str(request.getfixturevalue(PLACEHOLDERS[name])))
    argv = shlex.split(command, comments=True)
    while argv and re.fullmatch(r"[A-Z_]+=.*", argv[0]):
        name, _, value = argv.pop(0).partition("=")
        assert (name, value) == ("PYTHONPATH", "."), f"{command}: only PYTHONPATH=. is understood"
        monkeypatch.syspath_prepend(str(work))
    assert argv and argv[0] == "simeval", f"{command}: not a simeval command (give it a quick variant or move it)"
    monkeypatch.chdir(work)
    try:
        rc = main(argv[1:])
    except SystemExit as exc:  # --help
        rc = exc.code
    captured = capsys.readouterr()
    assert rc == 0, f"{command} exited {rc}:\n{captured.err[-3000:]}"
    assert captured.out.strip(), f"{command} printed nothing"


@pytest.mark.parametrize("snippet", RUNNABLE, ids=[s.id for s in RUNNABLE])
def test_readme_snippet_runs(snippet, readme_home, request, monkeypatch, capsys):
    if snippet.kind == "python":
        monkeypatch.chdir(readme_home)
        exec(compile(snippet.text, snippet.id, "exec"), {"__name__": "readme_snippet"})
    else:
        run_command(snippet.text, readme_home, request, monkeypatch, capsys)


def quick_variants_match():
    return [s for s in RUNNABLE if s.kind == "bash" and s.text != s.written]


@pytest.mark.parametrize("snippet", quick_variants_match(), ids=[s.id for s in quick_variants_match()])
def test_a_quick_variant_runs_the_same_subcommand_and_the_written_command_parses(snippet):
    """The command the README shows is not run, but every option of it must be one the CLI takes."""
    from simeval.app.cli import build_parser

    def words(command):
        return [w for w in shlex.split(command, comments=True) if not re.fullmatch(r"[A-Z_]+=.*", w)]

    def subcommand(command):
        w = words(command)
        return w[:3] if w[1:2] == ["data"] else w[:2]

    assert subcommand(snippet.text) == subcommand(snippet.written)
    if "--help" not in words(snippet.written):
        build_parser().parse_args(words(snippet.written)[1:])  # SystemExit(2) on an option it does not know


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(encoding="utf-8"), flags=re.M | re.S)
    return {slug(m.group(1)) for m in re.finditer(r"^#+\s+(.*)$", text, re.M)}


PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
LINKS = [(page, target) for page in PAGES for target in LINK.findall(page.read_text(encoding="utf-8"))
         if not re.match(r"[a-z]+:", target)]


@pytest.mark.parametrize("page, target", LINKS, ids=[f"{p.relative_to(ROOT)}->{t}" for p, t in LINKS])
def test_relative_links_resolve(page, target):
    path, _, anchor = target.partition("#")
    file = (page.parent / path).resolve() if path else page
    assert file.exists(), f"{page.relative_to(ROOT)}: {target}: no such file"
    assert ROOT in file.parents or file == ROOT, f"{page.relative_to(ROOT)}: {target} leaves the repository"
    if anchor and file.suffix == ".md":
        assert anchor in anchors(file), f"{page.relative_to(ROOT)}: {target}: no heading with that anchor"


def test_every_docs_page_is_linked_from_the_readme():
    linked = {(README.parent / t.partition("#")[0]).resolve() for p, t in LINKS if p == README}
    assert {p.resolve() for p in PAGES[1:]} <= linked
