"""Every fenced code block of README.md runs, as a user would run it from a clone.

Each block is one test case, named after its language and line:

- ``python``: executed with ``exec`` in a fresh namespace, from a temporary working directory;
- ``bash``: each command line run with bash in a temporary directory. ``pip install`` steps
  are left out (the package is installed already), and the rest of the line runs;
- ``toml``: a sensor spec file, loaded as ``--spec FILE.toml`` loads it;
- no language: a usage synopsis of ``insreplay`` or ``inssynth``. Every option it names must be
  one the command accepts, and where it lists the values of an option with fixed choices, they
  must be those choices.

The temporary directory holds a link to ``sample_logs/``, so the README's relative paths work,
and ``HOME`` points into it (the rerun CLI writes its settings there). A block preceded by
``<!-- not run: REASON -->`` is reported as skipped with that reason.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

FENCE = re.compile(r"^```(?P<lang>[\w-]*)\s*$")
NOT_RUN = re.compile(r"^<!--\s*not run:\s*(?P<reason>.+?)\s*-->$")
PIP_INSTALL = re.compile(r"^(python3?\s+-m\s+)?pip3?\s+install\b")
#: a synopsis's option followed by its listed values, e.g. ``--height baro|gnss``
LISTED_VALUES = re.compile(r"(?P<option>--[\w-]+)\s+(?P<values>[\w.]+(?:\|[\w.]+)+)")


@dataclass(frozen=True)
class Block:
    """One fenced code block of the README.

    Attributes
    ----------
    line : int
        1-based line of its opening fence.
    lang : str
        The fence's language, "" when it has none.
    text : str
        The block's content, without the fences.
    not_run : str or None
        The reason given by a ``<!-- not run: ... -->`` line just before it.
    """

    line: int
    lang: str
    text: str
    not_run: str | None

    @property
    def id(self) -> str:
        """The test id, e.g. ``python-L180``."""
        return f"{self.lang or 'synopsis'}-L{self.line}"


def readme_blocks(text: str) -> list[Block]:
    """The fenced code blocks of a Markdown text, in order.

    Raises
    ------
    ValueError
        A fence is left open, or a ``not run`` marker is not followed by a block.
    """
    lines = text.splitlines()
    blocks: list[Block] = []
    pending: tuple[int, str] | None = None  # (line, reason) of a marker waiting for its block
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        marker = NOT_RUN.match(line)
        fence = FENCE.match(line)
        if marker:
            pending = (i + 1, marker.group("reason"))
        elif fence:
            end = next((j for j in range(i + 1, len(lines)) if lines[j].strip() == "```"), None)
            if end is None:
                raise ValueError(f"README.md:{i + 1}: code block never closed")
            reason = pending[1] if pending else None
            body = "\n".join(lines[i + 1 : end]) + "\n"
            blocks.append(Block(i + 1, fence.group("lang"), body, reason))
            pending = None
            i = end
        elif line and pending:
            raise ValueError(f"README.md:{pending[0]}: 'not run' marker without a code block")
        i += 1
    if pending:
        raise ValueError(f"README.md:{pending[0]}: 'not run' marker without a code block")
    return blocks


BLOCKS = readme_blocks(README.read_text(encoding="utf-8"))


@pytest.fixture()
def workdir(tmp_path: Path) -> Path:
    """A temporary working directory with the sample logs, as in a clone's root."""
    (tmp_path / "sample_logs").symlink_to(ROOT / "sample_logs", target_is_directory=True)
    (tmp_path / "home").mkdir()
    return tmp_path


def _environment(workdir: Path) -> dict[str, str]:
    """This interpreter's scripts first on PATH (a venv need not be active), HOME inside."""
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    return dict(os.environ, PATH=path, HOME=str(workdir / "home"))


def command_lines(text: str) -> list[str]:
    """The command lines of a shell block: continuations joined, blanks and comments left out."""
    joined = text.replace("\\\n", " ")
    return [s for s in (line.strip() for line in joined.splitlines()) if s and s[0] != "#"]


def without_pip_install(line: str) -> str:
    """``line`` with its ``pip install`` steps (between ``&&``) taken out; "" if nothing is left."""
    steps = [step.strip() for step in line.split("&&")]
    return " && ".join(step for step in steps if not PIP_INSTALL.match(step))


def _run_python(block: Block, workdir: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """Execute a Python block in a fresh namespace from ``workdir``; returns the namespace."""
    monkeypatch.chdir(workdir)
    monkeypatch.setenv("HOME", str(workdir / "home"))
    code = compile(block.text, f"README.md:{block.line}", "exec")
    namespace: dict[str, Any] = {"__name__": "__readme__"}
    exec(code, namespace)  # the README's own snippet
    return namespace


def _run_shell(block: Block, workdir: Path) -> None:
    ran = 0
    for line in command_lines(block.text):
        command = without_pip_install(line)
        if not command:
            continue
        done = subprocess.run(
            ["bash", "-c", f"set -euo pipefail\n{command}"],
            cwd=workdir,
            env=_environment(workdir),
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert done.returncode == 0, (
            f"README.md:{block.line}: `{command}` exited {done.returncode}\n{done.stderr[-3000:]}"
        )
        ran += 1
    assert ran, f"README.md:{block.line}: nothing left to run once pip install is left out"


def _load_toml_spec(block: Block, workdir: Path) -> None:
    from replay.specs import load_spec

    path = workdir / "spec.toml"
    path.write_text(block.text, encoding="utf-8")
    spec = load_spec(path)
    assert spec.to_datasheet()


def _parser(command: str):
    """The argparse parser of one of our commands."""
    if command == "insreplay":
        from replay.cli import build_parser
    elif command == "inssynth":
        from synth.cli import build_parser
    else:
        raise AssertionError(f"a synopsis of an unknown command {command!r}")
    return build_parser()


def _check_synopsis(block: Block) -> None:
    words = block.text.split()
    assert words, f"README.md:{block.line}: empty code block"
    parser = _parser(words[0])
    actions = {opt: action for action in parser._actions for opt in action.option_strings}
    named = set(re.findall(r"(?<![\w-])(--?[a-zA-Z][\w-]*)", block.text))
    unknown = sorted(named - set(actions))
    assert not unknown, f"README.md:{block.line}: {words[0]} has no option {', '.join(unknown)}"
    for match in LISTED_VALUES.finditer(block.text):
        choices = actions[match.group("option")].choices
        if choices is not None:
            listed = set(match.group("values").split("|"))
            assert listed == {str(c) for c in choices}, (
                f"README.md:{block.line}: {match.group('option')} lists {sorted(listed)}, "
                f"{words[0]} accepts {sorted(map(str, choices))}"
            )


@pytest.mark.parametrize("block", BLOCKS, ids=[b.id for b in BLOCKS])
def test_readme_block_runs(block: Block, workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if block.not_run is not None:
        pytest.skip(f"README.md:{block.line} marked not run: {block.not_run}")
    if block.lang == "python":
        _run_python(block, workdir, monkeypatch)
    elif block.lang in ("bash", "sh", "shell"):
        _run_shell(block, workdir)
    elif block.lang == "toml":
        _load_toml_spec(block, workdir)
    elif block.lang == "":
        _check_synopsis(block)
    else:
        pytest.fail(
            f"README.md:{block.line}: no way to run a {block.lang!r} block: "
            "give it a language this test runs, or mark it <!-- not run: why -->"
        )


#: the command whose figures the README says its separate-scheme snippet reproduces
SEPARATE_CLAIM = "insreplay sample_logs/paper_exp2.mcap --scheme separate --init exact"
#: ... and its run_loose snippet
LOOSE_CLAIM = "insreplay sample_logs/paper_exp2.mcap --scheme loose"


def test_the_separate_snippet_gives_the_figures_the_readme_says(
    workdir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The README says which CLI row its run_separate snippet reproduces: hold it to that."""

    _hold_snippet_to_claim(
        "run_separate(", "solution", "separate", SEPARATE_CLAIM, workdir, monkeypatch, capsys
    )


def test_the_loose_snippet_gives_the_figures_the_readme_says(
    workdir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The README says its run_loose snippet starts as insreplay does: hold it to that row."""
    _hold_snippet_to_claim(
        "run_loose(", "result", "loose", LOOSE_CLAIM, workdir, monkeypatch, capsys
    )


def _hold_snippet_to_claim(
    call: str,
    name: str,
    scheme: str,
    claim: str,
    workdir: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The snippet calling ``call`` leaves ``name`` whose solution, judged on the grid as the
    README's snippet judges it, gives the RMS of ``scheme`` in ``claim``'s JSON to 1e-9."""
    import json

    from replay.cli import main
    from replay.metrics import errors, grid_rows

    assert f"`{claim}`" in " ".join(README.read_text(encoding="utf-8").split())
    (block,) = [b for b in BLOCKS if b.lang == "python" and call in b.text]
    namespace = _run_python(block, workdir, monkeypatch)
    found = namespace[name]
    nav = (found.solution if hasattr(found, "solution") else found).nav
    mine = errors(nav.rows(grid_rows(nav.t)), namespace["log"].truth).rms()
    capsys.readouterr()
    assert main([*claim.split()[1:], "--json"]) == 0
    cli = json.loads(capsys.readouterr().out)["schemes"][scheme]["rms"]
    for key, value in cli.items():
        assert mine[key] == pytest.approx(value, rel=1e-9), key


def test_the_readme_test_command_is_what_ci_runs() -> None:
    """The README's test command is marked not run (it is this suite): CI must run it instead."""
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    test_blocks = [b for b in BLOCKS if "pytest" in b.text and b.lang == "bash"]
    assert len(test_blocks) == 1, "the README has one test command"
    (line,) = command_lines(test_blocks[0].text)
    steps = [shlex.split(step) for step in line.split("&&")]
    for step in steps:
        if PIP_INSTALL.match(" ".join(step)):  # CI adds --quiet and similar flags
            assert step[-1] in ci and "pip install" in ci
        else:
            assert " ".join(step) in ci, f"CI does not run `{' '.join(step)}`"


def test_blocks_are_found_and_markers_need_a_block() -> None:
    blocks = readme_blocks("<!-- not run: shows a window -->\n```bash\nrerun x.rrd\n```\n")
    assert blocks == [Block(2, "bash", "rerun x.rrd\n", "shows a window")]
    with pytest.raises(ValueError, match="without a code block"):
        readme_blocks("<!-- not run: why -->\nsome prose\n")
    with pytest.raises(ValueError, match="never closed"):
        readme_blocks("```python\nprint(1)\n")
    assert without_pip_install("python3 -m pip install -e . && insreplay a.mcap") == (
        "insreplay a.mcap"
    )
    assert without_pip_install("pip install x") == ""
    assert {b.lang for b in BLOCKS} >= {"python", "bash", "toml", ""}
