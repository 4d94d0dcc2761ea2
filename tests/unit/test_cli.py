import json

import pytest

from errxfer.services.cli import main
from errxfer.services.cli.correct import calibrator_flags
from errxfer.services.cli.options import UsageError


def test_experiment_writes_the_documented_json(tmp_path, capsys):
    out = tmp_path / "e.json"
    png = tmp_path / "f.png"
    assert (
        main(["experiment", "--runs", "10", "--seed", "3", "--json", str(out), "--plot", str(png)])
        == 0
    )
    doc = json.loads(out.read_text())
    assert doc["runs"] == 10 and doc["seed"] == 3
    assert [r["rho"] for r in doc["results"]] == [0.2, 0.5, 0.9, 0.99]
    for r in doc["results"]:
        for key in ("rmse_position_m", "rmse_range_m", "rmse_bearing_rad"):
            assert set(r[key]) == {"raw", "corrected", "kf_raw", "kf_corrected"}
    assert doc["scenario"]["noise"]["sigma_range_m"] == 100.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    assert "position RMSE, m" in text and "took" in text


def test_flags_override_the_scenario_file(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text('steps = 20\ngain = "paper"\n[correlation]\nrho = 0.7\n')
    out = tmp_path / "e.json"
    assert (
        main(
            [
                "experiment",
                "--scenario",
                str(scenario),
                "--runs",
                "5",
                "--gain",
                "mmse",
                "--correlation",
                "coefficient",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    assert [r["rho"] for r in doc["results"]] == [0.7]  # the file's ρ, not the paper's sweep
    assert doc["scenario"]["gain"] == "mmse" and doc["scenario"]["steps"] == 20
    assert doc["scenario"]["correlation"]["model"] == "coefficient"
    out2 = tmp_path / "e2.json"
    assert (
        main(
            [
                "experiment",
                "--scenario",
                str(scenario),
                "--runs",
                "5",
                "--rho",
                "0.3",
                "--json",
                str(out2),
            ]
        )
        == 0
    )
    assert [r["rho"] for r in json.loads(out2.read_text())["results"]] == [0.3]


def test_schema_check_passes_on_the_checked_in_files(capsys):
    assert main(["schema", "--check"]) == 0


def test_correct_track_and_view_flags_name_slant_range_heights_and_conventions():
    from errxfer.services.cli import build_parser, correction_settings, viewer_settings

    args = build_parser().parse_args(
        [
            "correct",
            "--ground-range",
            "R2",
            "--default-altitude",
            "9000",
            "--sigma-default-altitude",
            "2000",
            "--azimuth",
            "R1=north_cw_deg",
            "--site",
            "R1=0,0,120",
        ]
    )
    settings = correction_settings(args)
    assert settings.ground_range == ["R2"]
    assert (settings.default_altitude_m, settings.sigma_default_altitude_m) == (9000.0, 2000.0)
    assert settings.azimuth == {"R1": "north_cw_deg"}
    assert settings.correlation.rho_pair == (0.0, 0.0)  # the live default
    engine = settings.engine_config()
    assert engine.ground_range == {"R2"} and engine.convention("R1").from_north
    view = viewer_settings(
        build_parser().parse_args(["view", "--site", "R1=5,6,70", "--ground-range", "R2"])
    )
    assert view.map_site_m("R1").tolist() == [5.0, 6.0, 70.0] and view.ground_range == ["R2"]
    with pytest.raises(UsageError, match="SENSOR=CONVENTION"):
        correction_settings(build_parser().parse_args(["correct", "--azimuth", "north_cw_deg"]))


def test_the_clock_check_is_on_by_default_and_off_by_the_word(monkeypatch):
    from errxfer.services.cli import build_parser, correction_settings

    monkeypatch.delenv("ERRXFER_CORRECT_MAX_CLOCK_SKEW_S", raising=False)
    parse = build_parser().parse_args
    assert correction_settings(parse(["correct"])).max_clock_skew_s == 180.0
    assert correction_settings(parse(["correct", "--max-clock-skew", "5"])).max_clock_skew_s == 5.0
    assert (
        correction_settings(parse(["correct", "--max-clock-skew", "off"])).max_clock_skew_s is None
    )
    monkeypatch.setenv("ERRXFER_CORRECT_MAX_CLOCK_SKEW_S", "off")
    assert correction_settings(parse(["correct"])).max_clock_skew_s is None


def test_the_views_clock_check_likewise(monkeypatch):
    """`errxfer view` checks a live feed's times against the wall clock; a replay turns it off
    (the demo's viewer, on its scenario's clock, has it off: test_viewer's demos are drawn)."""
    from errxfer.services.cli import build_parser, viewer_settings

    monkeypatch.delenv("ERRXFER_VIEW_MAX_CLOCK_SKEW_S", raising=False)
    parse = build_parser().parse_args
    assert viewer_settings(parse(["view"])).max_clock_skew_s == 180.0
    assert viewer_settings(parse(["view", "--max-clock-skew", "5"])).max_clock_skew_s == 5.0
    assert viewer_settings(parse(["view", "--max-clock-skew", "off"])).max_clock_skew_s is None
    monkeypatch.setenv("ERRXFER_VIEW_MAX_CLOCK_SKEW_S", "off")
    assert viewer_settings(parse(["view"])).max_clock_skew_s is None


@pytest.mark.parametrize(("speed", "centre_s"), [(1.0, 0.0), (None, 100.0), (5.0, 80.0)])
def test_a_live_simulation_is_stamped_near_the_wall_clock(speed, centre_s):
    """Its data time runs at `speed` times the clock and is nearest it half-way: a 200 s
    scenario streamed as fast as the bus takes it starts 100 s ago and ends 100 s ahead."""
    import time

    from errxfer.schemas import Scenario
    from errxfer.services.cli import near_wall_clock

    before = time.time()
    start = near_wall_clock(Scenario(), speed).feed.start_s
    assert before - centre_s - 1.0 <= start <= time.time() - centre_s


def _subparsers():
    import argparse

    from errxfer.services.cli import build_parser

    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return sub.choices


def _as_typed(value):
    """A default as the help should show it, computed apart from the CLI's own formatting."""
    if value is None or (isinstance(value, list | tuple | dict) and not value):
        return ["none"]
    if isinstance(value, bool):
        return ["on" if value else "off"]
    if hasattr(value, "kind"):  # a calibrator spec: its kind
        return [value.kind]
    if isinstance(value, list | tuple):
        return [v for x in value for v in _as_typed(x)]
    return [value]


#: Options of these commands that land in no settings field of their own (a nested spec, or no
#: setting): every other option's help names its field's default and variable.
NOT_SETTINGS = {
    "correct": {
        "--correlation",
        "--rho",
        "--alpha",
        "--calibrator",
        "--instance",
        *calibrator_flags(),
    },
    "track": set(),
    "view": set(),
}


def test_every_settings_flag_shows_its_field_s_real_default_and_variable():
    """Each flag whose value lands in a settings field shows `(default D; ERRXFER_...)`: D the
    model field's default (the command's own for the router's bus), the variable the model's
    env prefix and the field's name; the options of correct, track and view all do."""
    import re

    from pydantic_settings import BaseSettings

    from errxfer.services.bus.settings import BusSettings
    from errxfer.services.correction.settings import CorrectionSettings
    from errxfer.services.tracker.service import TrackerSettings
    from errxfer.services.viewer.service import ViewerSettings

    models: list[type[BaseSettings]] = [
        CorrectionSettings,
        TrackerSettings,
        ViewerSettings,
        BusSettings,
    ]
    fields = {
        f"{m.model_config['env_prefix']}{name}".upper(): (m, name)
        for m in models
        for name in m.model_fields
    }
    checked = 0
    for command, parser in _subparsers().items():
        own = parser.get_default("bus_defaults") or {}
        for action in parser._actions:
            if not action.option_strings or action.help is None or "-h" in action.option_strings:
                continue
            if action.default == "==SUPPRESS==":  # a global option, also after the command
                continue
            found = re.search(r"\(default (.*?); (ERRXFER_\w+)\)$", " ".join(action.help.split()))
            if found is None:
                if command in NOT_SETTINGS:
                    assert action.option_strings[0] in NOT_SETTINGS[command], (command, action)
                assert not action.dest.startswith("ERRXFER_"), (command, action.option_strings)
                continue
            shown, var = found.groups()
            model, name = fields[var]
            default = model.model_fields[name].get_default(call_default_factory=True)
            if model is BusSettings and name in own:
                default = own[name]
            want = _as_typed(default)
            got = shown.split(" ")
            assert len(got) == len(want), (command, action.option_strings, shown, default)
            for g, w in zip(got, want, strict=True):
                if isinstance(w, int | float):
                    assert float(g) == pytest.approx(w, rel=1e-5), (command, var, shown)
                else:
                    assert g == str(w), (command, var, shown)
            checked += 1
    assert checked > 60  # the bus's 12 flags on every bus command, correct's, track's, view's


def test_connect_is_zenoh_only_and_a_rerun_url_has_its_own_flag(capsys):
    from errxfer.services.cli import build_parser, bus_settings, viewer_settings

    url = "rerun+http://127.0.0.1:9876/proxy"
    for command in ("view", "correct", "tail"):
        rest = ["corrected/**"] if command == "tail" else []
        with pytest.raises(SystemExit) as refused:
            main([command, *rest, "--connect", url])
        assert refused.value.code == 2
        line = capsys.readouterr().err.splitlines()[-1]
        assert line == (
            f"errxfer {command}: error: argument --connect: takes zenoh endpoints; for the Rerun"
            f" viewer {url!r} use --rerun-connect {url}"
        )
    args = build_parser().parse_args(
        ["view", "--rerun-connect", url, "--connect", "tcp/127.0.0.1:7999"]
    )
    assert viewer_settings(args).connect == url
    assert bus_settings(args).connect == ["tcp/127.0.0.1:7999"]
    demo = build_parser().parse_args(["demo", "--rerun-connect", url, "--no-save"])
    assert viewer_settings(demo).connect == url and viewer_settings(demo).save is None
    assert str(viewer_settings(build_parser().parse_args(["demo"])).save) == "demo.rrd"


def test_the_router_s_own_bus_defaults_stand_under_the_environment(monkeypatch):
    from errxfer.services.cli import build_parser, bus_settings

    monkeypatch.delenv("ERRXFER_MODE", raising=False)
    monkeypatch.delenv("ERRXFER_LISTEN", raising=False)
    router = bus_settings(build_parser().parse_args(["router"]))
    assert (router.mode, router.listen, router.connect) == ("router", ["tcp/127.0.0.1:7447"], [])
    monkeypatch.setenv("ERRXFER_LISTEN", '["tcp/127.0.0.1:7998"]')
    assert bus_settings(build_parser().parse_args(["router"])).listen == ["tcp/127.0.0.1:7998"]
    given = build_parser().parse_args(["router", "--listen", "tcp/127.0.0.1:7997"])
    assert bus_settings(given).listen == ["tcp/127.0.0.1:7997"]
    assert bus_settings(build_parser().parse_args(["tail", "x"])).mode == "client"


def test_a_command_builds_only_its_own_group(monkeypatch):
    """`errxfer alive` imports no service's settings (a light health check)."""
    import subprocess
    import sys

    code = (
        "import sys; from errxfer.services.cli import build_parser, _command;"
        " build_parser(_command(['--log-level', 'INFO', 'alive', 'x'])).parse_args("
        "['--log-level', 'INFO', 'alive', 'x']);"
        " print(sorted(m for m in sys.modules if m.startswith('errxfer.services.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = out.stdout
    assert "errxfer.services.cli.ops" in loaded
    for heavy in (
        "errxfer.services.correction",
        "errxfer.services.viewer",
        "errxfer.services.tracker",
    ):
        assert heavy not in loaded


def test_simulate_demo_and_experiment_merge_a_scenario_one_way(tmp_path):
    """A flag's ρ replaces the file's ρ or α alike; the file's other fields stay."""
    from errxfer.services.cli import build_parser, load_scenario
    from errxfer.services.cli.scenario import merged_scenario

    path = tmp_path / "s.toml"
    path.write_text('steps = 7\n[correlation]\nalpha_per_m = 0.001\nmodel = "coefficient"\n')
    for command in ("simulate", "demo"):
        args = build_parser().parse_args([command, "--scenario", str(path), "--rho", "0.4"])
        s = load_scenario(args)
        assert (s.steps, s.correlation.rho, s.correlation.alpha_per_m) == (7, 0.4, None)
        assert s.correlation.model == "coefficient"
    s = merged_scenario(path, correlation_model="variance_share", gain="mmse")
    assert (s.correlation.alpha_per_m, s.correlation.model, s.gain) == (
        0.001,
        "variance_share",
        "mmse",
    )
