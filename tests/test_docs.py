"""The commands README.md and docs/*.md show are the CLIs' own: each ``python -m MODULE`` names a module whose
``build_parser()`` takes its subcommand and every flag shown with it (spelt out, not an abbreviation argparse would
also take), every value shown for a flag with choices is one of them, and its usage line names the command as the
docs do; a flag quoted anywhere else in the docs' code is one that some of these CLIs take. The parsers are built,
nothing runs. A renamed or dropped flag still reads well in a doc: only a user running it would notice."""
from __future__ import annotations

import argparse
import functools
import importlib
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
COMMAND = re.compile(r"python -m ([\w.]+)([^;#\n]*)")      # up to a `;` (a shell loop) or a `# comment`
FLAG = re.compile(r"(?<![\w-])--[A-Za-z][\w.-]*\w")
TOOL_FLAGS = {"--device.ssm.trajectories", "--lanechange.duration", "--offset.disable-normalization",  # SUMO's
              "--additional-files", "--fcd-output", "--start", "--quit-on-end"}
NOT_A_CLI = {"pytest", "pip", "venv"}


def code_texts(text: str) -> list[str]:
    """A doc's code: the lines of its fenced blocks (a ``\\`` continuation joined) and its inline spans (one
    line each: a span may wrap in the Markdown)."""
    blocks = re.findall(r"```[^\n]*\n(.*?)```", text, re.S)
    lines = [line for block in blocks for line in block.replace("\\\n", " ").splitlines()]
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    return lines + [" ".join(span.split()) for span in re.findall(r"`([^`]+)`", prose)]


def commands(text: str) -> list[tuple[str, str]]:
    """``(module, arguments)`` of every ``python -m`` command in a doc's code."""
    return [(m.group(1), m.group(2)) for code in code_texts(text) for m in COMMAND.finditer(code)
            if m.group(1) not in NOT_A_CLI]


@functools.cache
def cli_parser(module: str) -> argparse.ArgumentParser:
    return importlib.import_module(module).build_parser()


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return {name: sub for action in parser._actions if isinstance(action, argparse._SubParsersAction)
            for name, sub in action.choices.items()}


def shown_values(words: list[str], action: argparse.Action) -> list[str]:
    """The values the doc gives a flag (``words`` follow it): one, or all up to the next flag for a list flag;
    ``a|b`` is two; placeholders (``N``, ``DIR``, ``<x>``, ``…``) are none."""
    given = []
    for word in words[:1] if action.nargs in (None, "?") else words:
        if word.startswith(("-", "[")):
            break
        given += word.strip("[],").split("|")
    return [v for v in given if v and not v.isupper() and not re.search(r"[<…]|\.\.\.", v)]


def command_problems(module: str, arguments: str) -> list[str]:
    """What in ``python -m MODULE ARGUMENTS`` the module's parser would not take as written."""
    try:
        parser = cli_parser(module)
    except (ImportError, AttributeError) as exc:
        return [f"python -m {module}: no such CLI ({exc})"]
    problems = [] if parser.prog == f"python -m {module}" else [f"python -m {module}: usage names {parser.prog!r}"]
    words = arguments.split()
    subs = subcommands(parser)
    if subs and not (words and words[0] in subs):
        return [*problems, f"python -m {module}: {' '.join(words[:1]) or 'no subcommand'} is none of {list(subs)}"]
    if subs:
        parser, words = subs[words[0]], words[1:]
    for i, word in enumerate(words):
        for flag in FLAG.findall(word):
            action = parser._option_string_actions.get(flag)
            if action is None:
                problems.append(f"{parser.prog}: no flag {flag}")
            elif action.choices is not None:
                problems += [f"{parser.prog} {flag} {value}: not one of {list(action.choices)}"
                             for value in shown_values(words[i + 1:], action) if value not in action.choices]
    return problems


def every_flag(parser: argparse.ArgumentParser) -> set[str]:
    flags = set(parser._option_string_actions)
    for sub in subcommands(parser).values():
        flags |= every_flag(sub)
    return flags


def known_flags(modules: set[str]) -> set[str]:
    """The flags of every CLI in ``modules`` that has a parser (one without is reported by its commands)."""
    flags = set(TOOL_FLAGS)
    for module in modules:
        try:
            flags |= every_flag(cli_parser(module))
        except (ImportError, AttributeError):
            pass
    return flags


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_docs_commands_are_the_clis(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    problems = [p for module, arguments in commands(text) for p in command_problems(module, arguments)]
    modules = {m for path in DOCS for m, _ in commands(path.read_text(encoding="utf-8"))}
    quoted = {flag for code in code_texts(text) for flag in FLAG.findall(code)}
    problems += [f"{flag}: no CLI takes it" for flag in sorted(quoted - known_flags(modules))]
    assert not problems, f"{doc.name}:\n" + "\n".join(problems)


def test_a_misspelt_flag_or_value_is_caught() -> None:
    text = "```\npython -m sim_bridge.run --scenario sqm_w2 --durration 20 --pipeline of\n```\n"
    assert [p for m, a in commands(text) for p in command_problems(m, a)] == [
        "python -m sim_bridge.run: no flag --durration",
        "python -m sim_bridge.run --pipeline of: not one of ['auto', 'process', 'thread', 'off']"]
    assert command_problems("lagat.bench", "train --data x.csv --modle lstm") == [
        "python -m lagat.bench train: no flag --modle"]
    assert command_problems("lagat.data", "inspct x.csv") == [
        "python -m lagat.data: inspct is none of ['inspect']"]
