"""MkDocs hook: the configuration and command-line references, generated at build time.

A page holding the line `<!-- generated: config -->` gets one table per config section, made
from the fields themselves (`sguide.common.config.Config`: each section's dataclass fields,
their defaults, `metadata["help"]` and, where present, `metadata["why"]`). A page holding
`<!-- generated: cli -->` gets every `sguide` command's options, read from the argparse
parser that command really builds: the walk starts at the `sguide` command itself
(`sguide.cli`), runs each sub-command with `--help` and takes the parser it was about to
parse with, then its sub-parsers. So neither page can drift from the code.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import os
import posixpath
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mkdocs.structure.files import File, Files

CONFIG_MARK = "<!-- generated: config -->"
CLI_MARK = "<!-- generated: cli -->"
MESSAGES_MARK = "<!-- generated: messages -->"
KEYS_MARK = "<!-- generated: keys -->"


# Files outside docs/ that are pages of the site too (they stay where tests, scripts and
# GitHub readers find them): repository path -> page.
MIRRORED = {
    "RESULTS.md": "results.md",
    "BENCHMARKS.md": "benchmarks.md",
    "EXPERIMENTS.md": "experiments.md",
    "deploy/README.md": "deploy.md",
}
_LINK = re.compile(r"(!?\[[^\]]*\]\()([^)\s]+)(\))")


def on_files(files: Files, config: Any) -> Files:
    root = Path(config["config_file_path"]).parent
    for source, page in MIRRORED.items():
        files.append(File.generated(config, page, content=(root / source).read_text()))
    return files


def repository_path(page_uri: str) -> str:
    """Where a page's text lives in the repository."""
    for source, page in MIRRORED.items():
        if page == page_uri:
            return source
    return f"docs/{page_uri}"


def site_links(markdown: str, page_uri: str) -> str:
    """Links written for the repository (relative to the file's place in it) made links of the
    site: to a page under docs/, or to a mirrored file's page. Anything else is left as it
    is, so that a strict build names it."""
    here = posixpath.dirname(repository_path(page_uri))

    def fix(m: re.Match[str]) -> str:
        target = m.group(2)
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            return m.group(0)
        path, hash_, anchor = target.partition("#")
        where = posixpath.normpath(posixpath.join(here, path))
        if where in MIRRORED:
            site = MIRRORED[where]
        elif where.startswith("docs/"):
            site = where.removeprefix("docs/")
        else:
            return m.group(0)
        rel = posixpath.relpath(site, posixpath.dirname(page_uri) or ".")
        return f"{m.group(1)}{rel}{hash_}{anchor}{m.group(3)}"

    return _LINK.sub(fix, markdown)


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    markdown = site_links(markdown, page.file.src_uri)
    for mark, make in (
        (CONFIG_MARK, config_reference),
        (CLI_MARK, cli_reference),
        (MESSAGES_MARK, messages_reference),
        (KEYS_MARK, keys_reference),
    ):
        if mark in markdown:
            markdown = markdown.replace(mark, make())
    return markdown


# ----------------------------------------------------------------------------- config


def _cell(text: Any) -> str:
    """Text for one Markdown table cell: no line breaks, no bare pipes."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _section_classes() -> Iterator[tuple[str, type, Any]]:
    """(section name, its dataclass, its default instance) for every section of Config."""
    from sguide.common.config import Config

    defaults = Config()
    for section in dataclasses.fields(Config):
        value = getattr(defaults, section.name)
        yield section.name, type(value), value


def config_reference() -> str:
    out: list[str] = []
    for name, cls, value in _section_classes():
        doc = (cls.__doc__ or "").strip()
        out += [f"## `[{name}]`", "", doc, ""]
        out += ["| key | default | what it does |", "|---|---|---|"]
        whys: list[tuple[str, str]] = []
        for f in dataclasses.fields(cls):
            help_text = f.metadata.get("help", "")
            if not help_text:
                raise ValueError(f"config field {name}.{f.name} has no help string")
            default = getattr(value, f.name)
            cell = _cell(help_text)
            why = f.metadata.get("why")
            if why:
                whys.append((f.name, why))
                cell += f" ([why](#{name}-{f.name}-why))"
            out.append(f"| `{f.name}` | `{_cell(repr(default))}` | {cell} |")
        out.append("")
        for key, why in whys:
            out += [f"### `{name}.{key}` {{ #{name}-{key}-why }}", "", why.strip(), ""]
    return "\n".join(out)


# ----------------------------------------------------------------------------- keys and messages


def keys_reference() -> str:
    """The key table of the transport's keys module, as its docstring holds it."""
    from sguide.common.transport import keys

    rows = [line.strip() for line in (keys.__doc__ or "").splitlines()]
    table = [row.replace("``", "`") for row in rows if row.startswith("|")]
    if len(table) < 3:
        raise ValueError("sguide.common.transport.keys: its docstring has no key table")
    return "\n".join(table)


def messages_reference() -> str:
    """Every message dataclass of the transport's messages module: its fields and types."""
    import inspect

    from sguide.common.transport import messages

    out = ["| message | fields | what |", "|---|---|---|"]
    for name, cls in vars(messages).items():
        home = getattr(cls, "__module__", "")
        if not (inspect.isclass(cls) and dataclasses.is_dataclass(cls)):
            continue
        if not home.startswith(messages.__name__):
            continue
        fields = ", ".join(
            f"`{f.name}`: {_cell(getattr(f.type, '__name__', f.type))}"
            for f in dataclasses.fields(cls)
        )
        doc = _cell((cls.__doc__ or "").strip().split("\n\n")[0])
        if doc.startswith(f"{name}("):  # dataclass's own signature line: no docstring
            doc = ""
        out.append(f"| `{name}` | {fields} | {doc} |")
    return "\n".join(out)


# ----------------------------------------------------------------------------- command line


class _Captured(Exception):
    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self.parser = parser


@contextlib.contextmanager
def _capture_parsers() -> Iterator[None]:
    """While active, a parser asked to parse raises _Captured(itself) instead."""
    original = argparse.ArgumentParser.parse_known_args

    def capture(self: argparse.ArgumentParser, *args: Any, **kwargs: Any) -> Any:
        raise _Captured(self)

    argparse.ArgumentParser.parse_known_args = capture  # type: ignore[method-assign]
    try:
        yield
    finally:
        argparse.ArgumentParser.parse_known_args = original  # type: ignore[method-assign]


def command_parser(words: list[str]) -> tuple[argparse.ArgumentParser | None, str]:
    """The parser `sguide WORDS --help` parses with, or (None, the help it printed) for a
    command that prints its own help without argparse."""
    from sguide import cli

    printed = io.StringIO()
    with _capture_parsers(), contextlib.redirect_stdout(printed):
        try:
            cli.main([*words, "--help"])
        except _Captured as captured:
            return captured.parser, ""
        except SystemExit:
            pass
    return None, printed.getvalue()


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _flags(action: argparse.Action) -> str:
    if action.option_strings:
        flags = ", ".join(action.option_strings)
        if action.nargs != 0:
            metavar = action.metavar or action.dest.upper()
            flags += " " + (" ".join(metavar) if isinstance(metavar, tuple) else metavar)
        return flags
    return str(action.metavar or action.dest)


def _what(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    text = parser._get_formatter()._expand_help(action) if action.help else ""
    if action.choices and not isinstance(action, argparse._SubParsersAction):
        text += f" (one of: {', '.join(map(str, action.choices))})"
    quiet = (None, False, argparse.SUPPRESS, [])
    if action.option_strings and action.default not in quiet and "default" not in text:
        text += f" (default: {action.default})"
    return _cell(text)


def parser_reference(
    words: list[str], parser: argparse.ArgumentParser, summary: str = ""
) -> list[str]:
    level = "#" * (len(words) + 1)
    out = [f"{level} `sguide {' '.join(words)}`", ""]
    if summary:
        out += [f"*{_cell(summary)}*", ""]
    if parser.description:
        out += [_cell(parser.description), ""]
    usage = parser.format_usage().removeprefix("usage: ").strip()
    out += ["```text", f"usage: {usage}", "```", ""]
    rows = [a for a in parser._actions if a.help != argparse.SUPPRESS and a.dest != "help"]
    if rows:
        out += ["| argument | what it does |", "|---|---|"]
        out += [f"| `{_cell(_flags(a))}` | {_what(parser, a)} |" for a in rows]
        out.append("")
    if parser.epilog:
        out += ['??? note "More (the command\'s epilog)"', "", "    ```text"]
        out += [f"    {line}" for line in parser.epilog.splitlines()]
        out += ["    ```", ""]
    for name, sub in _subparsers(parser).items():
        out += parser_reference([*words, name], sub)
    return out


def cli_reference() -> str:
    from sguide import cli

    os.environ.setdefault("COLUMNS", "100")  # argparse's usage lines wrap at this width
    out = ["## `sguide`", "", "```text", cli.usage(), "```", ""]
    for name, (_, summary) in cli.COMMANDS.items():
        parser, printed = command_parser([name])
        if parser is not None:
            out += parser_reference([name], parser, summary)
            continue
        out += [f"## `sguide {name}`", "", f"*{_cell(summary)}*", ""]
        out += ["```text", printed.strip(), "```", ""]
        for sub in _dispatched_names(name):
            sub_parser, sub_printed = command_parser([name, sub])
            if sub_parser is not None:
                out += parser_reference([name, sub], sub_parser)
            else:
                out += [f"### `sguide {name} {sub}`", "", "```text", sub_printed.strip(), "```", ""]
    return "\n".join(out)


def _dispatched_names(command: str) -> tuple[str, ...]:
    """The names a command that dispatches by hand (no argparse: `sguide bench NAME`) takes:
    its module's NAMES."""
    import importlib

    from sguide import cli

    module = importlib.import_module(cli.COMMANDS[command][0])
    return tuple(getattr(module, "NAMES", ()))
