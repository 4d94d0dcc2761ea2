"""Test-wide settings: hypothesis runs derandomised, so the suite is the same on every run."""

from hypothesis import settings

settings.register_profile("errxfer", derandomize=True, print_blob=True)
settings.load_profile("errxfer")
