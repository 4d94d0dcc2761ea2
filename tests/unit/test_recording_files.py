"""A recording (`errxfer record`, `replay`) that is not as written: a line cut short (the
recorder killed mid-line), a time that is not one (NaN, negative, 10³⁰⁰): each is a
`RecordingError` that names its line, after the samples before it; before, a time of 10³⁰⁰ ended
the replay with an OverflowError and a NaN one was replayed unpaced."""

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
    ],
    ids=["cut short", "nan", "negative", "1e300", "words", "bad base64", "a list"],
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
