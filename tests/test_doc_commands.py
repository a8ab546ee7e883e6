"""Every command in a fenced block of the README and docs/ parses: each `python <file> ...` line is handed to that
file's own parser (tyro or argparse), which is stopped right after it accepted the flags, so nothing runs."""

import argparse
import re
import runpy
import shlex
import sys

import pytest
import tyro

from conftest import ROOT

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"(?ms)^[ \t]*```[a-z]*\n(.*?)^[ \t]*```")
LOOP = re.compile(r"\bfor (\w+) in (\S+)")


class Parsed(Exception):
    """Raised by the patched parsers once a command line was accepted."""


SEPARATORS = {";", "&", "&&", "|", "||", "do", "done", "then", "fi", "(", ")"}


def commands(page) -> list:
    """(python file, its argv) of every python command in the page's fenced blocks, shell loops' variables set to
    their first value and comments dropped."""
    found = []
    for block in FENCE.findall(page.read_text()):
        for line in block.replace("\\\n", " ").splitlines():
            for var, value in LOOP.findall(line):
                line = re.sub(rf"\$\{{?{var}\b\}}?", value, line)
            lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|()")
            lexer.whitespace_split = True
            try:
                tokens = list(lexer)
            except ValueError:  # not a shell line (a file listing's prose)
                continue
            words, part = [], []
            for word in tokens + [";"]:
                if word in SEPARATORS:
                    words.append(part)
                    part = []
                else:
                    part.append(word)
            for part in words:
                redirect = [i for i, w in enumerate(part) if w[:1] in "<>" or w[:2] in ("2>", "1>")]
                part = part[: redirect[0]] if redirect else part  # the redirection's target is no flag
                starts = [i for i, w in enumerate(part) if w in ("python", "python3") and i + 1 < len(part)]
                if starts and part[starts[0] + 1].endswith(".py"):
                    found.append((part[starts[0] + 1], part[starts[0] + 2 :]))
    return found


ALL = [(page.name, script, argv) for page in PAGES for script, argv in commands(page)]


def test_the_pages_hold_commands_of_every_kind():
    scripts = {script for _, script, _ in ALL}
    assert {"pebble_uniform.py", "pebble_minmax_kmeans.py", "benchmarks/feedback_efficiency.py"} <= scripts
    assert len(ALL) > 20


@pytest.fixture
def stop_after_parsing(monkeypatch):
    def tyro_cli(cls, *a, args=None, **k):
        tyro_cli.orig(cls, *a, args=args, **k)
        raise Parsed

    def parse_args(self, args=None, namespace=None):
        parse_args.orig(self, args, namespace)
        raise Parsed

    tyro_cli.orig, parse_args.orig = tyro.cli, argparse.ArgumentParser.parse_args
    monkeypatch.setattr(tyro, "cli", tyro_cli)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_args)


@pytest.mark.parametrize("page,script,argv", ALL, ids=[f"{p}:{s}:{i}" for i, (p, s, _) in enumerate(ALL)])
def test_a_documented_command_parses(page, script, argv, stop_after_parsing, monkeypatch, capsys):
    path = ROOT / script
    assert path.is_file(), f"{page}: {script} does not exist"
    monkeypatch.setattr(sys, "argv", [str(path), *argv])
    monkeypatch.syspath_prepend(str(path.parent))
    with pytest.raises((Parsed, SystemExit)) as exc:
        runpy.run_path(str(path), run_name="__main__")
    if exc.type is SystemExit:
        pytest.fail(f"{page}: `python {script} {shlex.join(argv)}` exits {exc.value.code}: {capsys.readouterr().err}")
