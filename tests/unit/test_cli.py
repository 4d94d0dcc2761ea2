import json

import pytest

from services.cli import main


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


@pytest.mark.parametrize("args", [["--runs", "0"], ["--rho", "1.5"]])
def test_bad_flags_exit_with_a_message(args):
    with pytest.raises(SystemExit, match="must be"):
        main(["experiment", *args])


def test_schema_check_passes_on_the_checked_in_files(capsys):
    assert main(["schema", "--check"]) == 0


def test_correct_track_and_view_flags_name_slant_range_heights_and_conventions():
    from services.cli import build_parser, correction_settings, viewer_settings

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
    with pytest.raises(SystemExit, match="SENSOR=CONVENTION"):
        correction_settings(build_parser().parse_args(["correct", "--azimuth", "north_cw_deg"]))


def test_the_clock_check_is_on_by_default_and_off_by_the_word(monkeypatch):
    from services.cli import build_parser, correction_settings

    monkeypatch.delenv("ERRXFER_CORRECT_MAX_CLOCK_SKEW_S", raising=False)
    parse = build_parser().parse_args
    assert correction_settings(parse(["correct"])).max_clock_skew_s == 180.0
    assert correction_settings(parse(["correct", "--max-clock-skew", "5"])).max_clock_skew_s == 5.0
    assert (
        correction_settings(parse(["correct", "--max-clock-skew", "off"])).max_clock_skew_s is None
    )
    monkeypatch.setenv("ERRXFER_CORRECT_MAX_CLOCK_SKEW_S", "off")
    assert correction_settings(parse(["correct"])).max_clock_skew_s is None


@pytest.mark.parametrize(("speed", "centre_s"), [(1.0, 0.0), (None, 100.0), (5.0, 80.0)])
def test_a_live_simulation_is_stamped_near_the_wall_clock(speed, centre_s):
    """Its data time runs at `speed` times the clock and is nearest it half-way: a 200 s
    scenario streamed as fast as the bus takes it starts 100 s ago and ends 100 s ahead."""
    import time

    from schemas import Scenario
    from services.cli import near_wall_clock

    before = time.time()
    start = near_wall_clock(Scenario(), speed).feed.start_s
    assert before - centre_s - 1.0 <= start <= time.time() - centre_s
