"""The command line's help: every command has an ``Examples:`` section whose commands parse,
every option shows its default (or that it is required), descriptions are wrapped, ``report``'s
four reports have their own help, ``--version``, a bare ``qmsr-oracle``, and a usage error that
points to the subcommand's own ``--help``."""

import argparse
import re
import shlex
import subprocess
import sys

import pytest

import qmsr_oracle
from qmsr_oracle.cli import main
from qmsr_oracle.cli._examples import EXAMPLES
from qmsr_oracle.cli._main import build_parser, parsers

PARSERS = list(parsers(build_parser()))
IDS = [" ".join(w) or "(top)" for w, _ in PARSERS]


def _leaf(words):
    parser = dict(PARSERS)[tuple(words)]
    return not any(isinstance(a, argparse._SubParsersAction) for a in parser._actions)


def test_every_command_is_listed():
    names = {" ".join(w) for w, _ in PARSERS}
    assert {"solve", "reduce", "synth", "verify", "train", "evaluate", "report baselines", "report coverage",
            "report all", "report router", "analyze removal", "analyze shapley", "analyze complementarity",
            "analyze transfer"} <= names
    assert set(EXAMPLES) == names | {""}, sorted(names ^ (set(EXAMPLES) - {""}))


@pytest.mark.parametrize("words,parser", PARSERS, ids=IDS)
def test_help_ends_with_examples_that_parse(words, parser, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    text = parser.format_help()
    assert "\nExamples:\n  qmsr-oracle " in text
    examples = text[text.index("\nExamples:\n"):]
    commands = [line.strip() for line in examples.splitlines() if line.startswith("  qmsr-oracle ")]
    assert len(commands) >= 2
    for command in commands:
        argv = shlex.split(command.split("&&")[0])[1:]
        if "--help" in argv:
            continue
        ns = build_parser().parse_args(argv)  # an unknown flag or a bad value exits 2 here
        assert ns.func is not None


@pytest.mark.parametrize("words,parser", PARSERS, ids=IDS)
def test_every_option_shows_its_default(words, parser):
    formatter = parser._get_formatter()
    for action in parser._actions:
        if not action.option_strings or action.help is argparse.SUPPRESS:
            continue
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            continue
        shown = formatter._get_help_string(action)
        assert re.search(r"default|required", shown), f"{' '.join(words)} {action.option_strings[0]}: {shown!r}"


@pytest.mark.parametrize("words,parser", PARSERS, ids=IDS)
def test_descriptions_are_wrapped(words, parser, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    text = parser.format_help()
    body = text[:text.index("\nExamples:\n")] if "\nExamples:\n" in text else text
    body = body[body.index("\n\n"):]  # the usage block is argparse's own (it never splits a group)
    long = [line for line in body.splitlines() if len(line) > 80]
    assert not long, long


def test_the_complementarity_choice_is_stated():
    text = dict(PARSERS)[("analyze", "complementarity")].format_help()
    assert " ".join(text.split()).count("(one of --targets, --solver is required)") == 2


def test_each_report_has_its_own_help():
    helps = {w[1]: "\n".join(re.findall(r"^  (--[\w-]+)", p.format_help(), flags=re.M))
             for w, p in PARSERS if len(w) == 2 and w[0] == "report"}
    assert set(helps) == {"baselines", "coverage", "all", "router"}
    assert "--shapley-budget" in helps["all"] and "--removal" in helps["all"]
    assert "--router" in helps["router"].split() and "--bootstrap" in helps["router"]
    assert "--solvers" in helps["coverage"]
    for name, text in helps.items():
        if name != "all":
            assert "--shapley-budget" not in text, name
        if name != "router":
            assert "--router" not in text.split() and "--bootstrap" not in text, name
        if name != "coverage":
            assert "--solvers" not in text, name
    assert len(set(helps.values())) == 4


@pytest.mark.parametrize("words", [w for w, _ in PARSERS if w and _leaf(w)], ids=lambda w: " ".join(w))
def test_usage_error_points_to_the_subcommands_help(words, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*words, "--no-such-option"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(f"qmsr-oracle {' '.join(words)}: error: ")
    assert err.rstrip().endswith(f"(see `qmsr-oracle {' '.join(words)} --help`)")


def test_unknown_option_after_valid_ones_names_the_subcommand(capsys):
    with pytest.raises(SystemExit):
        main(["report", "all", "--quiet", "--bogus"])
    err = capsys.readouterr().err
    assert "unrecognized arguments: --bogus" in err and "(see `qmsr-oracle report all --help`)" in err


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"qmsr-oracle {qmsr_oracle.__version__}"


def test_bare_command_prints_the_command_list():
    out = subprocess.run([sys.executable, "-m", "qmsr_oracle"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stderr == ""
    for name in ("solve", "reduce", "synth", "report", "verify", "analyze", "train", "evaluate"):
        assert re.search(rf"^    {name}\b", out.stdout, flags=re.M), name
    assert "Examples:" in out.stdout


def test_docs_cli_reference_is_the_parsers():
    """docs/cli.md's reference lists every option of every command with its help, as the parser has it."""
    from pathlib import Path

    from qmsr_oracle.cli._main import reference

    text = (Path(__file__).resolve().parent.parent / "docs" / "cli.md").read_text(encoding="utf-8")
    doc = text[text.index("<!-- reference:start -->\n") + 25:text.index("<!-- reference:end -->")]
    assert doc.strip() == reference().strip(), ("docs/cli.md's reference is stale: regenerate it "
                                                "(the command is in the section's introduction)")
    for words, parser in PARSERS:
        for action in parser._actions:
            if action.option_strings and action.help is not argparse.SUPPRESS and words:
                if not isinstance(action, argparse._HelpAction):
                    assert f"`{', '.join(action.option_strings)}`" in doc, (words, action.option_strings)
