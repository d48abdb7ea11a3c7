"""The README's commands against the CLI: every `occupancy` command in its bash blocks and inline code names a real
subcommand and only flags that subcommand accepts, so the documented commands cannot drift from the parser."""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

from occupancy_cli.main import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = [ROOT / "docs" / "own_rig.md"]  # docs pages whose commands are checked the same way


def _readme_commands(text: str) -> list[str]:
    """The lines of the markdown's ```bash blocks that run `occupancy` (directly or as `-m occupancy_cli`), then its
    inline code spans that do (a span may wrap over lines)."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith("occupancy ") or " -m occupancy_cli " in line:
                commands.append(line)
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    commands += [span.replace("\n", " ") for span in re.findall(r"`(occupancy\s[a-z]+\b[^`]*)`", prose)]
    return commands


def _subcommand_flags(parser: argparse.ArgumentParser) -> dict[str, set[str]]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {name: {opt for action in p._actions for opt in action.option_strings} for name, p in sub.choices.items()}


def _flags_of(command: str) -> tuple[str, list[str]]:
    """(subcommand, --flags) of one command line; brackets of optional parts and `=values` are dropped."""
    tokens = shlex.split(command.replace("[", " ").replace("]", " ").split(">")[0])
    start = tokens.index("occupancy_cli") if "occupancy_cli" in tokens else tokens.index("occupancy")
    flags = [t.split("=")[0] for t in tokens[start + 2 :] if t.startswith("--")]
    return tokens[start + 1], flags


def test_flags_of_reads_optional_parts_and_module_form():
    assert _flags_of("occupancy eval --model M [--split eval] [--figures N]") == (
        "eval",
        ["--model", "--split", "--figures"],
    )
    assert _flags_of("torchrun --nproc_per_node=2 -m occupancy_cli train --config tiny") == ("train", ["--config"])
    assert _flags_of("occupancy openapi > openapi/openapi.json") == ("openapi", [])


def _problems(commands: list[str]) -> list[str]:
    known = _subcommand_flags(build_parser())
    problems = []
    for command in commands:
        name, flags = _flags_of(command)
        if name not in known:
            problems.append(f"{command!r}: no subcommand {name!r}")
            continue
        problems += [f"{command!r}: {name} has no flag {f}" for f in flags if f not in known[name]]
    return problems


def test_readme_commands_use_real_subcommands_and_flags():
    commands = _readme_commands(README.read_text())
    assert len(commands) >= 20, commands
    problems = _problems(commands)
    assert not problems, "\n".join(problems)


def test_docs_commands_use_real_subcommands_and_flags():
    for page in DOCS:
        commands = _readme_commands(page.read_text())
        assert len(commands) >= 5, (page, commands)
        problems = _problems(commands)
        assert not problems, f"{page}:\n" + "\n".join(problems)
