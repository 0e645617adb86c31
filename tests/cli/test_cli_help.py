"""The command line explains itself: every option of every command has a help text, the
top-level help lists the commands one line each, help texts name only commands that
exist, and a mistyped command is one line. Pure argparse: nothing runs."""

import argparse
import re

import pytest

from app.cli.main import build_parser, main
from ui import launcher

#: commands a user of the README expects (a floor: the walk below must see at least these)
KNOWN = {"sim", "calibrate", "devices", "record", "evaluate", "bench", "demo", "serve", "area", "inspect", "board",
         "error-budget", "soak", "api-schema", "api-bench", "bench-refine"}


def _walk(parser, path):
    """(path, parser) of every parser in the tree, the top one first."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, [*path, name])


def _subcommand_helps(parser) -> dict[str, str]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return {a.dest: a.help for a in action._choices_actions}
    return {}


def _trees():
    return [("omnisurface", build_parser()), ("omnisurface (GUI)", launcher.build_gui_parser())]


def test_every_option_and_command_has_help():
    missing, seen = [], 0
    for top, parser in _trees():
        for path, p in _walk(parser, [top]):
            helps = _subcommand_helps(p)
            for action in p._actions:
                if isinstance(action, argparse._SubParsersAction):
                    missing += [f"{' '.join(path)} {n} (the command)" for n in action.choices
                                if not (helps.get(n) or "").strip()]
                    continue
                seen += 1
                if action.help is argparse.SUPPRESS or not (action.help or "").strip():
                    missing.append(f"{' '.join(path)} {'/'.join(action.option_strings) or action.dest}")
    assert seen > 150            # the walk reached every command's options
    assert not missing, "options without a help text: " + "; ".join(missing)


@pytest.mark.parametrize("which", ["cli", "gui"])
def test_top_level_help_lists_every_command_on_one_line(which, monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "80")
    helps = _subcommand_helps(build_parser())
    assert KNOWN <= set(helps)
    if which == "cli":
        assert main(["--help"]) == 0
        text = capsys.readouterr().out
    else:
        text = launcher.build_gui_parser().format_help()
    lines = text.splitlines()
    for name, what in helps.items():
        rows = [ln for ln in lines if re.match(rf"^\s+{re.escape(name)}\s{{2,}}\S", ln)]
        assert len(rows) == 1, f"{name}: {rows}"
        assert rows[0].split(None, 1)[1].strip() == what, f"{name}'s help is not whole on its line: {rows[0]!r}"
        assert len(rows[0]) <= 80


def _mentions(text: str):
    """The command words after each ``omnisurface`` in ``text``."""
    for m in re.finditer(r"omnisurface((?: [a-z][a-z0-9-]*)+)", text):
        yield m.group(1).split()


def test_help_texts_name_only_commands_that_exist():
    parser = build_parser()
    tree = {tuple(path[1:]): p for path, p in _walk(parser, ["omnisurface"])}
    bad, n = [], 0
    for top, root in _trees():
        for path, p in _walk(root, [top]):
            texts = [p.description or "", p.epilog or ""] + [a.help or "" for a in p._actions
                                                          if a.help is not argparse.SUPPRESS]
            texts += list(_subcommand_helps(p).values())
            for text in texts:
                for words in _mentions(str(text)):
                    n += 1
                    # the longest run of words that is a command; the first must be one
                    if (words[0],) not in tree:
                        bad.append(f"{' '.join(path)}: 'omnisurface {' '.join(words)}'")
                    elif len(words) > 1 and _subcommand_helps(tree[(words[0],)]) and (words[0], words[1]) \
                            not in tree:
                        bad.append(f"{' '.join(path)}: 'omnisurface {' '.join(words[:2])}'")
    assert n >= 3                  # serve --calib, sim calibrate --no-area, demo --calib name commands
    assert not bad, "help names commands that do not exist: " + "; ".join(bad)


@pytest.mark.parametrize("entry", ["launcher", "cli"])
def test_unknown_command_is_one_line(entry, capsys):
    run = launcher.main if entry == "launcher" else main
    assert run(["nosuchcommand"]) == 2
    out = capsys.readouterr()
    err = out.err.strip()
    assert "\n" not in err and out.out == ""
    assert err.startswith("omnisurface: error: unknown command 'nosuchcommand' (choose from ")
    listed = set(err.split("(choose from ", 1)[1].rstrip(")").split(", "))
    assert listed == set(_subcommand_helps(build_parser()))


def test_unknown_subcommand_is_one_line(capsys):
    assert main(["sim", "rendr"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("omnisurface: error: unknown command 'rendr' of omnisurface sim "
                   "(choose from render, bench, calibrate, bump)")
