"""A recording (`errxfer record`, `replay`) that is not as written: a line cut short (the
recorder killed mid-line), a time that is not one (NaN, negative, 10³⁰⁰): each is a
`RecordingError` that names its line, after the samples before it; before, a time of 10³⁰⁰ ended
the replay with an OverflowError and a NaN one was replayed unpaced. So is a key no sample has:
before, a wildcard (`errxfer/radar/**`) was put as it was, and every radar's subscribers took
it, a key zenoh refuses (`errxfer/radar/R1?x=1`) ended the replay with a ZError traceback, and
one outside the recording's root was put on its tail after the replaying bus's root (`--all`)."""

from __future__ import annotations

import json

import pytest

from errxfer.services.recording import format as fmt

GOOD = {"t_s": 1765616400.5, "key": "errxfer/radar/R1", "encoding": "application/json"}


@pytest.mark.parametrize(
    "line",
    [
        '{"t_s": 1765616401.0, "key": "errxfer/ra',  # cut short
        json.dumps({**GOOD, "t_s": float("nan"), "payload": "{}"}),
        json.dumps({**GOOD, "t_s": -5.0, "payload": "{}"}),
        json.dumps({**GOOD, "t_s": 1e300, "payload": "{}"}),
        json.dumps({**GOOD, "t_s": "noon", "payload": "{}"}),
        json.dumps({**GOOD, "payload_b64": "not base64!"}),
        json.dumps([1, 2]),
        *(
            json.dumps({**GOOD, "key": key, "payload": "{}"})
            for key in ("errxfer/radar/**", "errxfer/radar/*", "errxfer/radar/$*")
        ),
        *(
            json.dumps({**GOOD, "key": key, "payload": "{}"})
            for key in ("errxfer/radar/R1?x=1", "errxfer//R1", "errxfer/radar/R1/", "")
        ),
        json.dumps({**GOOD, "key": "other/radar/R1", "payload": "{}"}),
    ],
    ids=[
        "cut short",
        "nan",
        "negative",
        "1e300",
        "words",
        "bad base64",
        "a list",
        *("a wildcard key: replayed to every key it matches",) * 3,
        *("a key zenoh refuses: the replay ended with its traceback",) * 4,
        "a key outside the root: replayed as errxfer + 'r/radar/R1'",
    ],
)
def test_a_line_not_as_written_is_an_error_that_names_it(tmp_path, line):
    path = tmp_path / "r.jsonl"
    path.write_text(
        fmt.header("errxfer") + "\n" + json.dumps({**GOOD, "payload": "{}"}) + "\n" + line + "\n"
    )
    root, records = fmt.read(path)
    assert root == "errxfer"
    first = next(records)
    assert (first.t_s, first.payload) == (GOOD["t_s"], b"{}")
    with pytest.raises(fmt.RecordingError, match=f"{path}:3: not a recorded sample"):
        next(records)


def test_a_root_that_is_not_a_concrete_key_is_not_a_recording(tmp_path):
    """A root of `errxfer/**` would make every key `errxfer/**/...` its own."""
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps({"errxfer_recording": fmt.FORMAT, "root": "errxfer/**"}) + "\n")
    with pytest.raises(fmt.RecordingError, match=f"{path}:1: not an errxfer recording"):
        fmt.read(path)
