"""``--help`` of every console script, every sub-command and every ``python -m`` entry point exits
0 with a usage line.

The commands come from pyproject.toml's ``[project.scripts]``, from the argparse parsers themselves
and from the modules' ``__main__`` guards, so a new sub-command or entry point is covered without
a change here. The parsers run in-process; one subprocess per console script runs the installed
entry point.
"""
import argparse
import functools
import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS: dict[str, str] = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
PACKAGES = ("model", "server", "client")


@functools.cache
def parser_of(script: str) -> argparse.ArgumentParser:
    """The parser of a console script: its module's ``build_parser()``."""
    module = importlib.import_module(SCRIPTS[script].split(":")[0])
    return module.build_parser()


def command_paths(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """The parser's own path and those of all its sub-commands, depth first: ``[(), ("serve",), ...]``."""
    paths = [path]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                paths += command_paths(sub, (*path, name))
    return paths


def main_modules() -> list[str]:
    """Modules of the packages that run as ``python -m MODULE`` through a ``main(argv)``."""
    names = []
    for package in PACKAGES:
        for file in sorted((ROOT / package).rglob("*.py")):
            text = file.read_text()
            if 'if __name__ == "__main__":' in text and "def main(argv" in text:
                names.append(".".join(file.relative_to(ROOT).with_suffix("").parts))
    return names


COMMANDS = [(script, path) for script in SCRIPTS for path in command_paths(parser_of(script))]


def test_every_script_has_sub_commands_to_check():
    assert {script for script, path in COMMANDS if path} == set(SCRIPTS)


@pytest.mark.parametrize("script, path", COMMANDS, ids=[" ".join((script, *path)) for script, path in COMMANDS])
def test_help_of_every_command_exits_0_with_usage(script, path, capsys):
    with pytest.raises(SystemExit) as exit:
        parser_of(script).parse_args([*path, "--help"])
    out = capsys.readouterr().out
    assert exit.value.code == 0
    assert out.startswith(f"usage: {' '.join((script, *path))}") and len(out.splitlines()) > 2


@pytest.mark.parametrize("module", main_modules())
def test_help_of_every_python_m_entry_point_exits_0_with_usage(module, capsys):
    with pytest.raises(SystemExit) as exit:
        importlib.import_module(module).main(["--help"])
    assert exit.value.code == 0
    assert capsys.readouterr().out.startswith("usage: ")


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_installed_entry_point_answers_help(script):
    executable = Path(sys.executable).parent / script
    assert executable.is_file(), f"{executable} is not installed: pip install -e ."
    done = subprocess.run([str(executable), "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"usage: {script}")
