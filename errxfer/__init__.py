"""errxfer: error transfer between the targets of a radar scan, streamed over Eclipse Zenoh.

The one import package of the distribution. The repository keeps its rooms at the top
(`services/`, `schemas/`); `errxfer/services` and `errxfer/schemas` link to them, so that the
code, mypy and a built wheel all see them as `errxfer.services` and `errxfer.schemas`.
"""

from importlib.metadata import version

__version__ = version("errxfer")
