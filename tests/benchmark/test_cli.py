"""The command line: every option explained, clear errors."""

from __future__ import annotations

import argparse

import pytest

from benchmark.__main__ import _parser, main


def _actions(parser):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sub in a.choices.values():
                yield from _actions(sub)
        elif not isinstance(a, argparse._HelpAction):
            yield parser.prog, a


def test_every_option_has_help():
    missing = [f"{prog} {a.option_strings or a.dest}" for prog, a in _actions(_parser())
               if not a.help]
    assert missing == []
    text = _parser().format_help()
    for cmd in ("run", "report", "demo", "generate", "demonstrations"):
        assert cmd in text


def test_clear_errors(tmp_path, capsys):
    with pytest.raises(SystemExit, match="needs --model"):
        main(["run", "--agent", "openai", "-o", str(tmp_path / "x"), "--limit", "1"])
    with pytest.raises(SystemExit, match="has no rounds.jsonl"):
        main(["report", str(tmp_path)])
    with pytest.raises(SystemExit, match="unknown case"):
        main(["run", "--agent", "imc", "-o", str(tmp_path / "y"), "--case-id", "nope"])
    with pytest.raises(SystemExit):
        main(["run", "--agent", "imc", "--variant", "short", "-o", str(tmp_path)])
    assert "invalid choice: 'short'" in capsys.readouterr().err
