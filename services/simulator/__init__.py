"""The simulator: a Scenario streamed the way live feeds arrive."""
