"""The pure core of errxfer: numpy and filterpy only, no IO.

One module per concern: `geometry`, `reference` (eq. 4), `calibration` (eq. 5), `transfer`
(eqs. 1, 6-13), `correction` (the per-scan step), `tracking`, `metrics`, `scenario`. A test
reads the imports of every module here and fails if zenoh, rerun or pydantic-settings appears.
"""
