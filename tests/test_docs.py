"""The documentation: its snippets run, its links resolve, its site builds strictly.

- Every shell or Python block marked `<!-- cheap -->` (the line before its fence) in the
  README, the root documents, deploy/README.md and docs/ runs and exits 0, from a scratch
  folder that sees the checkout's files: a documented command cannot rot. Cheap means no
  training: `--help`, `sguide worlds ...`, config printing, an env made and reset.
- Every relative link of those documents names a file inside the repository (GitHub shows
  them as they are; mkdocs checks only the site's own pages).
- `gym.make` makes the environments in a fresh interpreter that has not imported sguide.
- The docs hook generates the configuration reference from the config's fields (help, and
  the longer `why` where a field has one) and the CLI reference from the real parsers.
- A strict build of a copy of the site with a dangling link fails, naming the page.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOT_DOCS = ["README.md", "RESULTS.md", "BENCHMARKS.md", "EXPERIMENTS.md", "deploy/README.md"]
CHEAP_MARK = "<!-- cheap -->"
FENCE = re.compile(r"^```(\w+)\s*$")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
BIN = Path(sys.executable).parent  # the venv's console scripts (`sguide`, `mkdocs`)


def documents() -> list[Path]:
    return [REPO / p for p in ROOT_DOCS] + sorted((REPO / "docs").rglob("*.md"))


@dataclasses.dataclass(frozen=True)
class Snippet:
    where: str  # file:line of the fence
    language: str
    code: str


def cheap_snippets(text: str, where: str) -> list[Snippet]:
    """The fenced blocks that follow a `<!-- cheap -->` line, in order."""
    lines = text.splitlines()
    found = []
    for i, line in enumerate(lines):
        if line.strip() != CHEAP_MARK:
            continue
        fence = FENCE.match(lines[i + 1]) if i + 1 < len(lines) else None
        if fence is None:
            raise ValueError(f"{where}:{i + 1}: {CHEAP_MARK} must stand right before a ``` fence")
        end = lines.index("```", i + 2)
        found.append(Snippet(f"{where}:{i + 2}", fence.group(1), "\n".join(lines[i + 2 : end])))
    return found


def all_cheap_snippets() -> list[Snippet]:
    out = []
    for path in documents():
        out += cheap_snippets(path.read_text(), str(path.relative_to(REPO)))
    return out


def test_the_snippet_reader_finds_marked_blocks_only() -> None:
    text = "x\n<!-- cheap -->\n```bash\nsguide --help\n```\n\n```bash\nsguide train\n```\n"
    assert cheap_snippets(text, "t.md") == [Snippet("t.md:3", "bash", "sguide --help")]
    with pytest.raises(ValueError, match="t.md:1: <!-- cheap --> must stand right before"):
        cheap_snippets("<!-- cheap -->\ntext\n", "t.md")
    snippets = all_cheap_snippets()
    where = {s.where.split(":")[0] for s in snippets}
    assert {"README.md", "docs/getting-started.md", "docs/worlds.md"} <= where, where
    assert {s.language for s in snippets} <= {"bash", "sh", "python"}


def scratch_checkout(tmp_path: Path) -> Path:
    """A folder whose entries are the checkout's (linked), to run snippets in: they read the
    shipped files by their repository paths and write only new names into it."""
    work = tmp_path / "work"
    work.mkdir()
    for entry in REPO.iterdir():
        if entry.name not in {".git", ".venv", "runs", "build"}:
            (work / entry.name).symlink_to(entry)
    return work


@pytest.mark.slow
@pytest.mark.parametrize("snippet", all_cheap_snippets(), ids=lambda s: s.where)
def test_a_cheap_documented_snippet_runs(snippet: Snippet, tmp_path: Path) -> None:
    work = scratch_checkout(tmp_path)
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
    if snippet.language == "python":
        argv = [sys.executable, "-c", snippet.code]
    else:
        argv = ["bash", "-euo", "pipefail", "-c", snippet.code]
    done = subprocess.run(argv, cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{snippet.where}:\n{snippet.code}\n{done.stdout}\n{done.stderr}"
    assert done.stdout.strip(), f"{snippet.where} printed nothing"


def test_every_relative_link_of_the_documents_is_a_file_in_the_repository() -> None:
    bad = []
    for path in documents():
        text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # code is not links
        for target in LINK.findall(text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            file = (path.parent / target.split("#")[0]).resolve()
            if not file.is_relative_to(REPO) or not file.exists():
                bad.append(f"{path.relative_to(REPO)}: {target}")
        for outside in ("DESIGN.md", "/work/"):  # the team's spec; a machine's own folders
            if outside in path.read_text():
                bad.append(f"{path.relative_to(REPO)}: cites {outside}")
    assert not bad, bad


def test_gym_make_needs_no_import_of_sguide_first(tmp_path: Path) -> None:
    code = (
        "import sys, gymnasium as gym\n"
        "assert not any(m.split('.')[0] == 'sguide' for m in sys.modules), 'imported early'\n"
        "env = gym.make('sguide.common.sim:sguide/Stage-v0')\n"
        "obs, info = env.reset(seed=0)\n"
        "obs, reward, terminated, truncated, info = env.step(env.action_space.sample())\n"
        "print(obs.shape, sorted(k for k in gym.registry if k.startswith('sguide/')))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert "(124,) ['sguide/Gazebo-v0', 'sguide/Stage-v0']" in done.stdout, done.stdout


def load_hook():
    spec = importlib.util.spec_from_file_location("docs_hook", REPO / "docs/hooks/reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_config_reference_is_every_field_with_its_help_and_why(monkeypatch) -> None:
    from sguide.common import config

    hook = load_hook()
    text = hook.config_reference()
    for section in dataclasses.fields(config.Config):
        assert f"## `[{section.name}]`" in text
        for f in dataclasses.fields(type(getattr(config.Config(), section.name))):
            assert f"| `{f.name}` |" in text, f"{section.name}.{f.name}"

    @dataclasses.dataclass
    class Toy:
        """A toy section."""

        speed: float = dataclasses.field(
            default=0.5, metadata={"help": "How fast, m/s.", "why": "Measured: 0.5 is best."}
        )
        plain: int = dataclasses.field(default=3, metadata={"help": "A count."})

    @dataclasses.dataclass
    class ToyConfig:
        toy: Toy = dataclasses.field(default_factory=Toy)

    monkeypatch.setattr(config, "Config", ToyConfig)
    toy = hook.config_reference()
    assert "| `speed` | `0.5` | How fast, m/s. ([why](#toy-speed-why)) |" in toy
    assert "### `toy.speed` { #toy-speed-why }\n\nMeasured: 0.5 is best." in toy
    assert "| `plain` | `3` | A count. |" in toy and "toy-plain-why" not in toy


def test_the_cli_reference_is_read_from_the_real_parsers() -> None:
    from sguide import cli

    text = load_hook().cli_reference()
    for name in cli.COMMANDS:
        assert f"## `sguide {name}`" in text, name
    assert "### `sguide worlds generate`" in text and "| `--count COUNT` |" in text
    assert "### `sguide bench env`" in text
    train = text[text.index("## `sguide train`") : text.index("## `sguide eval`")]
    assert "| `--steps STEPS` | env steps of training (default 100000) |" in train


@pytest.mark.slow
def test_a_strict_build_with_a_dangling_link_fails_naming_the_page(tmp_path: Path) -> None:
    site = tmp_path / "site"
    site.mkdir()
    shutil.copytree(REPO / "docs", site / "docs")
    shutil.copy(REPO / "mkdocs.yml", site)
    for doc in ROOT_DOCS:
        (site / doc).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / doc, site / doc)
    worlds = site / "docs" / "worlds.md"
    worlds.write_text(worlds.read_text() + "\nSee [the lost page](no-such-page.md).\n")
    done = subprocess.run(
        [str(BIN / "mkdocs"), "build", "--strict", "--site-dir", str(tmp_path / "out")],
        cwd=site,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode != 0, done.stdout + done.stderr
    assert "worlds.md" in done.stderr and "no-such-page.md" in done.stderr, done.stderr


def test_every_results_folder_has_a_manifest_and_is_cited_by_the_docs() -> None:
    from sguide.common.config import read_toml

    folders = sorted(p for p in (REPO / "results").iterdir() if p.is_dir())
    assert folders, "results/ holds the experiments the docs' tables rest on"
    problems = []
    for folder in folders:
        where = folder.relative_to(REPO)
        path = folder / "manifest.toml"
        if not path.exists():
            problems.append(f"{where}: no manifest.toml")
            continue
        manifest = read_toml(path, ValueError, str(where / "manifest.toml"))
        for key in ("command", "commit", "date", "cited_by"):
            if not manifest.get(key):
                problems.append(f"{where}/manifest.toml: no {key}")
        if not re.fullmatch(r"[0-9a-f]{40}", str(manifest.get("commit", ""))):
            problems.append(f"{where}/manifest.toml: commit is not a full hash")
        if not re.fullmatch(r"\d{4}-\d\d-\d\d", str(manifest.get("date", ""))):
            problems.append(f"{where}/manifest.toml: date is not YYYY-MM-DD")
        for doc in manifest.get("cited_by", []):
            if f"results/{folder.name}/" not in (REPO / doc).read_text():
                problems.append(f"{where}: {doc} does not cite it")
    assert not problems, problems
