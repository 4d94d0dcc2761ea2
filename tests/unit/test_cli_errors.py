"""Ordinary mistakes end in one line naming the flag, variable or file, exit status 2, through
every command (`main`); --debug shows the traceback; the help of every command is complete."""

import argparse
import shlex
import socket
import subprocess
import sys
import time
import typing
from pathlib import Path

import pytest
from pydantic import ValidationError

from errxfer.schemas.messages import Rejection
from errxfer.services.cli import build_parser, correction_settings, main
from errxfer.services.demo import free_endpoint


def _one_line(argv, capsys):
    """main's exit status and the one line it ended with on stderr (argparse's after its usage)."""
    code: object
    try:
        code = main(argv)
    except SystemExit as exit:
        code = exit.code
    out = capsys.readouterr()
    assert "Traceback" not in out.err and "Traceback" not in out.out
    return code, out.err.splitlines()[-1]


def _files(tmp_path: Path) -> dict[str, Path]:
    files = {
        "bad_toml": "steps = \n",
        "bad_json": '{"steps": }',
        "fields_toml": "steps = 0\nbogus = 1\n",
        "nested_json": '{"correlation": {"rho": 2}}',
        "calibrator_toml": '[calibrator]\nkind = "window"\nlength = 0\n',
    }
    for name, text in files.items():
        (tmp_path / name.replace("_", ".")).write_text(text)
    paths = {name: tmp_path / name.replace("_", ".") for name in files}
    return paths | {"missing": tmp_path / "missing.toml"}


#: A command line (its files named in braces) and the line it ends with.
MISTAKES = [
    (
        "simulate --scenario {missing}",
        "errxfer: error: {missing}: No such file or directory",
    ),
    (
        "demo --scenario {bad_toml}",
        "errxfer: error: {bad_toml}: Invalid value (at line 1, column 9)",
    ),
    (
        "experiment --scenario {bad_json}",
        "errxfer: error: {bad_json}: Expecting value: line 1 column 11 (char 10)",
    ),
    (
        "simulate --scenario {fields_toml}",
        "errxfer: error: {fields_toml}: steps: must be >= 1, got 0; bogus: unknown field",
    ),
    (
        "demo --scenario {nested_json}",
        "errxfer: error: {nested_json}: correlation.rho: must be <= 1, got 2",
    ),
    (
        "experiment --scenario {calibrator_toml}",
        "errxfer: error: {calibrator_toml}: calibrator.window.length: must be >= 1, got 0",
    ),
    (
        "correct --rho 2",
        "errxfer: error: --rho: must be <= 1, got 2",
    ),
    (
        "simulate --rho 2",
        "errxfer: error: --rho: must be <= 1, got 2",
    ),
    (
        "demo --rho 2",
        "errxfer: error: --rho: must be <= 1, got 2",
    ),
    (
        "demo --scans 0",
        "errxfer: error: --scans: must be >= 1, got 0",
    ),
    (
        "correct --rho 0.1 0.2 0.3",
        "errxfer: error: --rho takes one value or one per channel (two), got 3",
    ),
    (
        "correct --rho 0.5 --alpha 0.001",
        "errxfer: error: give --rho or --alpha (ρ = exp(-α·d)), not both",
    ),
    (
        "correct --gate-probability 2",
        "errxfer: error: --gate-probability: must be < 1, got 2",
    ),
    (
        "track --accel-sigma -1",
        "errxfer: error: --accel-sigma: must be >= 0, got -1",
    ),
    (
        "experiment --rho 1.5",
        "errxfer experiment: error: argument --rho: must be in [0, 1], got 1.5",
    ),
    (
        "experiment --runs 0",
        "errxfer experiment: error: argument --runs: must be >= 1, got 0",
    ),
    (
        "tail x --count 0",
        "errxfer tail: error: argument --count: must be >= 1, got 0",
    ),
    (
        "alive x --connect foo",
        "errxfer alive: error: argument --connect: not a zenoh endpoint "
        "(PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447), got 'foo'",
    ),
    (
        "router --listen tcp/127.0.0.1:99999",
        "errxfer: error: zenoh refused the session's configuration: invalid port value",
    ),
    (
        "router --zenoh-config {missing}",
        "errxfer: error: {missing}: No such file or directory (os error 2)",
    ),
    (
        "correct --site R1=1,2,3,4",
        "errxfer: error: --site takes ID=X,Y or ID=X,Y,Z, got 'R1=1,2,3,4'",
    ),
    (
        "demo --seed -1",
        "errxfer demo: error: argument --seed: must be >= 0, got -1",
    ),
    (
        "replay {missing}",
        "errxfer: error: {missing}: No such file or directory",
    ),
    (
        "import --radar {missing} --out {missing}.jsonl",
        "errxfer: error: {missing}: No such file or directory",
    ),
    (
        "import --out {missing}.jsonl",
        "errxfer: error: import: give at least one --radar or --gps CSV file",
    ),
    (
        "deploy-config {missing}",
        "errxfer: error: {missing}: No such file or directory",
    ),
    (
        "router --zenoh-overrides {bad_json}",
        'errxfer: error: {bad_json}: <string>:1 Unexpected "}}" at column 11',
    ),
    (
        "--log-level bogus alive x",
        "errxfer: error: argument --log-level: invalid choice: 'BOGUS' (choose from "
        "'DEBUG', 'INFO', 'WARNING', 'ERROR', 'CRITICAL')",
    ),
    (
        "alive x --log-level bogus",
        "errxfer alive: error: argument --log-level: invalid choice: 'BOGUS' (choose "
        "from 'DEBUG', 'INFO', 'WARNING', 'ERROR', 'CRITICAL')",
    ),
    (
        "correct --window-length 5",
        "errxfer: error: --window-length applies to --calibrator window, which is not given",
    ),
    (
        "correct --calibrator kalman --window-length 5",
        "errxfer: error: --window-length applies to --calibrator window, not kalman",
    ),
    (
        "correct --calibrator window --window-length 0",
        "errxfer: error: --window-length: must be >= 1, got '0'",
    ),
]


@pytest.mark.parametrize(("argv", "line"), MISTAKES)
def test_an_ordinary_mistake_is_one_line_naming_what_was_wrong_and_exit_status_2(
    argv, line, tmp_path, capsys
):
    files = {name: str(path) for name, path in _files(tmp_path).items()}
    argv = shlex.split(argv.format(**files))
    assert _one_line(argv, capsys) == (2, line.format(**files))


def test_a_bad_variable_is_named_by_the_variable_and_a_flag_by_the_flag(monkeypatch, capsys):
    monkeypatch.setenv("ERRXFER_CORRECT_GATE_PROBABILITY", "3")
    monkeypatch.setenv("ERRXFER_CORRECT_INBOX_CAPACITY", "0")  # a setting without a flag
    code, line = _one_line(["correct"], capsys)
    assert code == 2
    assert line == (
        "errxfer: error: ERRXFER_CORRECT_GATE_PROBABILITY: must be < 1, got '3';"
        " ERRXFER_CORRECT_INBOX_CAPACITY: must be >= 1, got '0'"
    )
    monkeypatch.delenv("ERRXFER_CORRECT_INBOX_CAPACITY")
    monkeypatch.delenv("ERRXFER_CORRECT_GATE_PROBABILITY")
    monkeypatch.setenv("ERRXFER_CORRECT_CALIBRATOR", '{"kind": "window", "length": 0}')
    assert _one_line(["correct"], capsys) == (
        2,
        "errxfer: error: ERRXFER_CORRECT_CALIBRATOR.window.length: must be >= 1, got 0",
    )
    monkeypatch.delenv("ERRXFER_CORRECT_CALIBRATOR")
    monkeypatch.setenv("ERRXFER_CORRECT_GATE_PROBABILITY", "3")
    assert _one_line(["correct", "--gate-probability", "1.5"], capsys) == (
        2,
        "errxfer: error: --gate-probability: must be < 1, got 1.5",
    )


def test_a_busy_listen_port_is_one_line(capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code, line = _one_line(["router", "--listen", f"tcp/127.0.0.1:{port}"], capsys)
    assert code == 2
    assert line.startswith(
        "errxfer: error: zenoh refused the session's configuration: Can not create a new TCP"
        f" listener bound to tcp/127.0.0.1:{port}"
    )
    assert "Address already in use" in line and ".rs:" not in line


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_shows_the_traceback_instead(where):
    argv = ["demo", "--scans", "0"]
    with pytest.raises(ValidationError, match="steps"):
        main(["--debug", *argv] if where == "before" else [*argv, "--debug"])


def test_an_unexpected_exception_is_an_internal_error_line_and_exit_status_1(monkeypatch, capsys):
    def broken(args):
        raise KeyError("a bug")

    monkeypatch.setattr("errxfer.services.cli.schema.run", broken)
    assert _one_line(["schema"], capsys) == (
        1,
        "errxfer: internal error: KeyError: 'a bug' (re-run with --debug for the traceback,"
        " and report it)",
    )
    with pytest.raises(KeyError):
        main(["schema", "--debug"])

    def refused(args):  # a model no flag, variable or file of the command fills: a bug
        Rejection.model_validate({"service": "x"})

    monkeypatch.setattr("errxfer.services.cli.schema.run", refused)
    code, line = _one_line(["schema"], capsys)
    assert (code, line) == (
        1,
        "errxfer: internal error: ValidationError: 6 validation errors for Rejection (re-run with"
        " --debug for the traceback, and report it)",
    )


def test_log_level_goes_before_or_after_the_command_in_any_case():
    parse = build_parser().parse_args
    assert parse(["alive", "x"]).log_level == "WARNING"
    assert parse(["--log-level", "info", "alive", "x"]).log_level == "INFO"
    assert parse(["alive", "x", "--log-level", "debug"]).log_level == "DEBUG"
    assert (
        parse(["--log-level", "ERROR", "alive", "x", "--log-level", "debug"]).log_level == "DEBUG"
    )
    assert parse(["--debug", "alive", "x"]).debug and parse(["alive", "x", "--debug"]).debug


@pytest.mark.parametrize(
    "command", [["state", "R1"], ["alive", "correction"], ["track"], ["simulate", "--fast"]]
)
def test_an_unreachable_router_is_said_at_once_and_ends_in_one_line(command):
    """Nobody listens on the endpoint: the waiting line comes as the 3 s wait begins (at least
    2.5 s before the end), the command ends with one line and exit status 2, no traceback."""
    endpoint = free_endpoint()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "errxfer",
            *command,
            "--connect",
            endpoint,
            "--connect-timeout",
            "3",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    first = proc.stderr.readline()
    said = time.monotonic()
    rest = proc.stderr.read()
    waited_s = time.monotonic() - said
    assert proc.wait(timeout=30) == 2
    assert first.rstrip().endswith(
        f"waiting for a zenoh router at {endpoint} (up to 3 s; ERRXFER_CONNECT_TIMEOUT_S)"
    ), first
    assert waited_s > 2.5, waited_s
    assert rest.splitlines() == [
        f"errxfer: error: could not connect to a zenoh router at {endpoint} (up to 3 s): none is"
        " running there, or it refuses these credentials or certificates"
    ]


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_every_command_has_a_description_and_examples_and_every_option_its_default():
    for name, parser in _subparsers().items():
        assert parser.description, name
        examples = (parser.epilog or "").splitlines()
        assert examples[0] == "examples:", name
        assert len([e for e in examples[1:] if e.startswith(f"  errxfer {name}")]) >= 2, name
        formatter = parser._get_formatter()
        for action in parser._actions:
            default = action.default
            if not action.option_strings or default in (None, False, [], argparse.SUPPRESS):
                continue
            text = " ".join((formatter._get_help_string(action) or "").split())
            typed = " ".join(map(str, default)) if isinstance(default, list) else str(default)
            assert f"(default {typed}" in text or f"(default {float(default):g}" in text, (
                name,
                action.option_strings,
                text,
            )
        assert "examples:\n  errxfer" in parser.format_help(), name


def test_the_calibrator_flags_are_the_registry_s_and_land_in_its_spec():
    """One flag --KIND-FIELD per field of each [calibrator] spec (the union's members, read apart
    from the CLI), its help showing the field's default; given with its kind, it sets the field."""
    from errxfer.schemas.scenario import BiasModelCalibrator, CalibratorSpec, KalmanCalibrator

    specs = typing.get_args(typing.get_args(CalibratorSpec)[0])
    want = {
        f"--{s.model_fields['kind'].default}-{f}".replace("_", "-"): s.model_fields[f]
        for s in specs
        for f in s.model_fields
        if f != "kind"
    }
    correct = _subparsers()["correct"]
    kinds = tuple(f"--{s.model_fields['kind'].default}-".replace("_", "-") for s in specs)
    got = {
        a.option_strings[0]: a
        for a in correct._actions
        if a.option_strings and a.option_strings[0].startswith(kinds)
    }
    assert set(got) == set(want)
    for flag, field in want.items():
        default = field.default
        if isinstance(default, list):
            shown = " ".join(default)
        else:
            shown = "none" if default is None else f"{default:g}"
        assert f"(default {shown})" in (got[flag].help or ""), flag
    parse = build_parser().parse_args
    kalman = parse(["correct", "--calibrator", "kalman", "--kalman-q-range-m2-per-s", "0.5"])
    assert correction_settings(kalman).calibrator == KalmanCalibrator(q_range_m2_per_s=0.5)
    bias = [
        "correct",
        "--calibrator",
        "bias_model",
        "--bias-model-parameters",
        "range_offset_m",
        "bearing_offset_rad",
        "--bias-model-observable-ratio",
        "0.01",
    ]
    assert correction_settings(parse(bias)).calibrator == BiasModelCalibrator(
        parameters=["range_offset_m", "bearing_offset_rad"], observable_ratio=0.01
    )


def test_make_run_installs_only_what_running_needs_and_make_test_the_rest():
    root = Path(__file__).resolve().parents[2]
    run = subprocess.run(
        ["make", "--no-print-directory", "-n", "-B", "run"],
        cwd=root,
        capture_output=True,
        text=True,
    )
    test = subprocess.run(
        ["make", "--no-print-directory", "-n", "-B", "lint"],
        cwd=root,
        capture_output=True,
        text=True,
    )
    installs = [line for line in run.stdout.splitlines() if "pip install" in line and "-e" in line]
    assert installs == [".venv/bin/python -m pip install --quiet -e ."], run.stdout
    assert "pip install --quiet -e '.[dev]'" in test.stdout
    assert run.stdout.splitlines()[-1] == ".venv/bin/errxfer demo"
