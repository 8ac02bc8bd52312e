"""sma_hil.outputs in-process: which outputs :func:`check` refuses and with which words,
:func:`atomic`'s whole-or-nothing files, the signals that raise :class:`Interrupted`, the
console whose reader went away. (The command line's side: tests/cli/test_outputs.py.)"""

from __future__ import annotations

import io
import os
import signal
import threading

import pytest

from sma_hil import outputs
from sma_hil.errors import InputError


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_inside_the_block_raises_interrupted_and_the_handlers_come_back(sig):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with pytest.raises(outputs.Interrupted) as caught, outputs.raise_on_signals():
        os.kill(os.getpid(), sig)          # the handler runs at the next bytecode
        for _ in range(1000):
            pass
    assert caught.value.signum == sig and str(caught.value) == signal.Signals(sig).name
    assert {s: signal.getsignal(s) for s in before} == before


def test_outside_the_main_thread_the_handlers_are_left_alone():
    seen = []

    def body():
        with outputs.raise_on_signals():
            seen.append(signal.getsignal(signal.SIGINT))

    before = signal.getsignal(signal.SIGINT)
    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    assert seen == [before]


def test_a_new_file_in_an_existing_directory_may_be_written(tmp_path):
    assert outputs.check(tmp_path / "new.csv", "--out") == tmp_path / "new.csv"


def test_an_existing_file_is_refused_unless_forced(tmp_path):
    old = tmp_path / "old.csv"
    old.write_text("x")
    with pytest.raises(InputError, match=r"^--out .*old\.csv exists; give force=True to "
                                         r"overwrite it$"):
        outputs.check(old, "--out")
    assert outputs.check(old, "--out", force=True) == old


def test_a_directory_is_refused_even_forced(tmp_path):
    with pytest.raises(InputError, match=r"^--log .* is a directory$"):
        outputs.check(tmp_path, "--log", force=True)


@pytest.mark.parametrize("spelling", ["same", "dotted", "symlink", "hardlink", "not yet"])
def test_the_commands_own_input_is_refused_however_spelled_and_forced(tmp_path, spelling):
    log = tmp_path / "run.mcap"
    if spelling != "not yet":
        log.write_bytes(b"log")
    out = {"same": log, "dotted": tmp_path / "." / "run.mcap", "not yet": log,
           "symlink": tmp_path / "link.mcap", "hardlink": tmp_path / "hard.mcap"}[spelling]
    if spelling == "symlink":
        out.symlink_to(log)
    if spelling == "hardlink":
        os.link(log, out)
    with pytest.raises(InputError, match="is the input file: it would be replaced by its own "
                                         "output; name another file$"):
        outputs.check(out, "--out", force=True, inputs=(tmp_path / "other.mcap", log))


def test_another_file_beside_the_input_is_fine(tmp_path):
    log = tmp_path / "run.mcap"
    log.write_bytes(b"log")
    assert outputs.check(tmp_path / "replay.mcap", "--out", inputs=(log,)) == \
        tmp_path / "replay.mcap"


def test_a_missing_directory_is_refused_but_the_one_the_command_creates(tmp_path):
    missing = tmp_path / "runs" / "a.mcap"
    with pytest.raises(InputError, match=r"^--log .*a\.mcap: the directory .*runs does not "
                                         r"exist$"):
        outputs.check(missing, "--log")
    with pytest.raises(InputError):
        outputs.check(missing, "--log", creatable_dir=tmp_path / "elsewhere")
    assert outputs.check(missing, "--log", creatable_dir=tmp_path / "runs") == missing
    assert outputs.check(missing, "--log", creatable_dir=tmp_path / "." / "runs") == missing


def test_atomic_puts_the_whole_file_in_place_only_at_the_end(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("old")
    with outputs.atomic(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".out.partial-")
        assert tmp.name.endswith(f"-{os.getpid()}.csv")
        tmp.write_text("new")
        assert target.read_text() == "old"
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]


@pytest.mark.parametrize("error", [RuntimeError("disk"), KeyboardInterrupt(),
                                   outputs.Interrupted(signal.SIGTERM)])
def test_atomic_leaves_the_old_file_and_no_partial_one_when_the_writing_fails(tmp_path, error):
    target = tmp_path / "out.csv"
    target.write_text("old")
    with pytest.raises(type(error)), outputs.atomic(target) as tmp:
        tmp.write_text("half")
        raise error
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]


def test_atomic_fails_cleanly_when_nothing_was_written(tmp_path):
    target = tmp_path / "out.csv"
    with pytest.raises(FileNotFoundError), outputs.atomic(target):
        pass                              # nothing written: nothing to rename
    assert list(tmp_path.iterdir()) == []


def test_a_reader_gone_is_broken_pipe_for_the_command_line(tmp_path):
    read, write = os.pipe()
    os.close(read)
    with open(write, "w") as fh:
        console = outputs.console(fh)
        with pytest.raises(BrokenPipeError):
            console.on_broken_pipe()


def test_progress_off_a_terminal_shows_nothing(capfd):
    with outputs.progress(10.0, "work", show=False) as done:
        done(5.0)
    with outputs.progress(10.0, "work") as done:     # stderr is not a terminal here
        done(5.0)
    assert capfd.readouterr() == ("", "")



def test_the_console_writes_to_its_file_with_the_options_given():
    buffer = io.StringIO()
    console = outputs.console(buffer, width=37, highlight=False)
    console.print("[bold]summary[/bold] 1.5")
    assert buffer.getvalue() == "summary 1.5\n"
    assert console.width == 37
