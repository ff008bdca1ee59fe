"""The command line's contracts for a new user (docs/CONTRACTS.md): output paths checked before
any work, bad input refused with exit 2 naming it, one table of exit statuses documented in
every command's --help, an internal error of its own (70), ``aac --version``."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from tools.cli import build_parser, main
from tools.exit_codes import EXIT_BAD_INPUT, EXIT_INTERNAL, MEANINGS

AAC = Path(sys.executable).with_name("aac")

# every command that writes an output folder / file, with the least it needs to start
OUTPUT_COMMANDS = {
    "simulate": ["simulate", "--scenario", "horizontal", "--quiet", "--out"],
    "hil": ["hil", "--scenario", "horizontal", "--quiet", "--out"],
    "reproduce": ["reproduce", "--quiet", "--out"],
    "faults": ["faults", "--quiet", "--out"],
    "emulate": ["emulate", "--scenario", "horizontal", "-i", "virtual", "--out"],
    "timing": ["timing", "--simulated-clock", "--quiet", "--report"],
}


# What any run of these commands goes through: none of it may be called before the output is checked.
_RUN_ENTRY_POINTS = frozenset({"run_hil", "simulate", "run_simulation3d", "Firmware.__init__",
                               "HilWorld.__init__"})


def _run_main(argv, capsys):
    """(exit status, stderr, the run entry points that were called) of ``aac ARGV``."""
    called = set()

    def profile(frame, event, _arg):
        if event == "call" and frame.f_code.co_qualname in _RUN_ENTRY_POINTS:
            called.add(frame.f_code.co_qualname)

    sys.setprofile(profile)
    try:
        rc = main(argv)
    finally:
        sys.setprofile(None)
    return rc, capsys.readouterr().err, called


def _unwritable_folder() -> Path | None:
    """A folder this process cannot write in, whoever it runs as (root included), or None."""
    for candidate in ("/sys", "/proc/sys"):
        folder = Path(candidate)
        if not folder.is_dir():
            continue
        try:
            handle, name = tempfile.mkstemp(dir=folder)
        except OSError:
            return folder
        os.close(handle)
        os.unlink(name)
    return None


@pytest.mark.parametrize("command", sorted(OUTPUT_COMMANDS))
def test_output_that_is_an_existing_file_is_refused_before_the_run(command, tmp_path, capsys):
    target = tmp_path / "a-file"
    target.write_text("keep me\n")
    rc, err, called = _run_main(OUTPUT_COMMANDS[command] + [str(target)], capsys)
    assert rc == EXIT_BAD_INPUT
    assert str(target) in err and "not a folder" in err and "Traceback" not in err
    assert target.read_text() == "keep me\n"
    assert not called  # refused up front: no run started
    assert [p.name for p in tmp_path.iterdir()] == ["a-file"]  # no staging left behind


@pytest.mark.parametrize("command", ["simulate", "hil", "timing"])
def test_output_below_a_file_is_refused(command, tmp_path, capsys):
    (tmp_path / "f").write_text("")
    rc, err, _ = _run_main(OUTPUT_COMMANDS[command] + [str(tmp_path / "f" / "run")], capsys)
    assert rc == EXIT_BAD_INPUT and "is not a folder" in err


@pytest.mark.skipif(_unwritable_folder() is None, reason="no folder here refuses writes to this user")
@pytest.mark.parametrize("command", sorted(OUTPUT_COMMANDS))
def test_unwritable_output_is_refused_before_the_run(command, capsys):
    folder = _unwritable_folder()
    rc, err, _ = _run_main(OUTPUT_COMMANDS[command] + [str(folder / "aac-run")], capsys)
    assert rc == EXIT_BAD_INPUT
    assert "cannot write" in err and str(folder) in err and "Traceback" not in err


def test_dbc_output_checks(tmp_path, capsys):
    rc, err, _ = _run_main(["dbc", "--out", str(tmp_path)], capsys)
    assert rc == EXIT_BAD_INPUT and "is a folder" in err
    folder = _unwritable_folder()
    if folder is not None:
        rc, err, _ = _run_main(["dbc", "--out", str(folder / "aac.dbc")], capsys)
        assert rc == EXIT_BAD_INPUT and "cannot write" in err
    rc, _, _ = _run_main(["dbc", "--out", str(tmp_path / "aac.dbc")], capsys)
    assert rc == 0 and (tmp_path / "aac.dbc").is_file()


@pytest.mark.parametrize("argv", [
    ["hil", "--scenario", "horizontal", "--out", "x", "--seed", "-3"],
    ["faults", "--out", "x", "--seed", "-1"],
    ["timing", "--seed", "-3"],
    ["hil", "--scenario", "horizontal", "--out", "x", "--seed", "two"],
    ["firmware", "-b", "-5"],
    ["emulate", "--scenario", "horizontal", "-b", "0"],
])
def test_bad_options_exit_2_naming_the_option(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert ("--seed" in err or "--bitrate" in err) and "Traceback" not in err


def test_bad_bus_interface_in_the_configuration_exits_2(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[bus]\ninterface = "nope"\n')
    rc, err, _ = _run_main(["simulate", "--scenario", "horizontal", "--out", str(tmp_path / "o"),
                            "--config", str(cfg)], capsys)
    assert rc == EXIT_BAD_INPUT and "bus.interface" in err and "'nope'" in err
    assert main(["firmware", "--config", str(cfg), "--log-level", "error"]) == EXIT_BAD_INPUT


def test_messages_name_the_key_once_and_show_plain_numbers(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[firmware]\nrate_hz = -3.0\n")
    rc, err, _ = _run_main(["simulate", "--scenario", "horizontal", "--out", str(tmp_path / "o"),
                            "--config", str(cfg)], capsys)
    assert rc == EXIT_BAD_INPUT and err.count("firmware.rate_hz") == 1, err
    assert "firmware: firmware." not in err
    csv = tmp_path / "back.csv"
    csv.write_text("t,y1,z1,theta1\n" + "".join(f"{t},0,0,0\n" for t in
                                                 (0.0, 0.1, 0.2, 0.3, 0.495, 0.49, 0.6)))
    rc, err, _ = _run_main(["simulate", "--scenario", str(csv), "--out", str(tmp_path / "o")], capsys)
    assert rc == EXIT_BAD_INPUT
    assert "0.495 then 0.49" in err and "np." not in err, err


def test_unexpected_error_has_a_status_of_its_own(monkeypatch, tmp_path, capsys):
    import tools.runs

    def broken(*_args, **_kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(tools.runs, "simulate_command", broken)
    rc, err, _ = _run_main(["simulate", "--scenario", "horizontal", "--out", str(tmp_path / "o")],
                           capsys)
    assert rc == EXIT_INTERNAL == 70
    first = err.splitlines()[0]
    assert first.startswith("aac simulate: internal error: ZeroDivisionError: a bug")
    assert "Traceback (most recent call last)" in err
    assert not (tmp_path / "o").exists()


def test_every_command_documents_its_exit_statuses():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._group_actions[0])))
    assert set(sub.choices) >= {"simulate", "hil", "faults", "dbc", "reproduce", "firmware",
                                "emulate", "timing"}
    for name, p in sub.choices.items():
        text = p.format_help()
        assert "exit status:" in text, name
        assert "   0  " in text and "70  internal error" in text, name
    fw = sub.choices["firmware"].format_help()
    for code in (0, 2, 3, 4, 5, 6, 7, 70):
        assert f"\n  {code:>3}  " in fw, code
    assert sub.choices["timing"].format_help().count("\n    1  over budget") == 1
    assert "\n    1  " not in sub.choices["simulate"].format_help()  # simulate has no check to fail
    top = parser.format_help()
    for code, meaning in MEANINGS.items():
        assert f"{code:>3}  {meaning.split()[0]}" in top, code


def test_version_from_the_package_metadata():
    from importlib.metadata import version

    out = subprocess.run([str(AAC), "--version"], capture_output=True, text=True, check=True).stdout
    assert out.strip() == f"aac {version('aac-stewart')}"
