"""Library messages in the caller's words: the same bad input through the Python API reads
``log=``, ``force=True``, ``controller="pid"``, and through the command line ``--log``,
``--force``, ``--controller pid`` (one InputError, two renderings)."""

from __future__ import annotations

import re

import pytest

import sma_hil
from sma_hil import cli
from sma_hil.errors import OPTIONS, InputError, render

#: A command-line option's flag inside a message (``--log``, ``-i/``).
FLAG = re.compile(r"(?<![\w-])(--[a-z][\w-]*|-[ic](?=[/ ]|$))")


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "taken.mcap").write_bytes(b"a run's log")


#: (the API's keyword arguments, the command line's, the API's words, the command line's)
CASES = {
    "existing log": (dict(log="taken.mcap", lockstep=True),
                     ["--log", "taken.mcap", "--lockstep"],
                     ["log= taken.mcap exists; give force=True"],
                     ["--log taken.mcap exists; give --force"]),
    "log not .mcap": (dict(log="run.txt"), ["--log", "run.txt"],
                      ["log= must end in .mcap"], ["--log must end in .mcap"]),
    "reference without pid": (dict(reference="step:theta=0.2"),
                              ["--reference", "step:theta=0.2"],
                              ["reference= is the angle reference of controller='pid'"],
                              ["--reference is the angle reference of --controller pid"]),
    "faults on a bus": (dict(interface="virtual", channel="x", faults="drop=0.1"),
                        ["-i", "virtual", "-c", "x", "--faults", "drop=0.1"],
                        ["faults= applies to the embedded emulated rig"],
                        ["--faults applies to the embedded emulated rig"]),
    "can_config and a bus": (dict(can_config=True, interface="virtual"),
                             ["--can-config", "-i", "virtual"],
                             ["can_config=True takes the bus", "drop interface=/channel="],
                             ["--can-config takes the bus", "drop -i/-c"]),
    "channel alone": (dict(channel="can0"), ["-c", "can0"],
                      ["name it with interface="], ["name it with -i"]),
    "live view": (dict(live_view="[::1", lockstep=True), ["--live", "[::1", "--lockstep"],
                  ["live_view= [::1: not HOST:PORT"], ["--live [::1: not HOST:PORT"]),
}


@pytest.mark.parametrize("case", CASES)
def test_the_api_and_the_command_line_each_read_their_own_words(case, capsys):
    kwargs, argv, api_words, cli_words = CASES[case]
    with pytest.raises(InputError) as info:
        sma_hil.run(None, duration_s=0.1, **kwargs)
    text = str(info.value)
    for words in api_words:
        assert words in text, text
    assert not FLAG.search(text), text                     # no command-line flag left
    assert "{" not in text
    assert cli.main(["run", "--duration", "0.1", *argv]) == 2
    line = capsys.readouterr().err.strip()
    for words in cli_words:
        assert words in line, line
    assert "=True" not in line and "interface=" not in line and "{" not in line


def test_every_option_renders_both_ways():
    for name, option in OPTIONS.items():
        assert render(f"{{{name}}}", cli=True) == option.cli
        api = render(f"{{{name}}}", cli=False)
        assert api == (f"{option.api}=True" if option.switch else f"{option.api}=")
        assert render(f"give {{{name}=7}}", cli=True) == f"give {option.cli} 7"


def test_braces_that_name_no_option_are_left_alone():
    text = "config: {'a': 1} and {not_an_option} and {log"
    assert render(text, cli=True) == render(text, cli=False) == text
