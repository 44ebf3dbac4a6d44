"""Pipeline stages: each reads its configuration and input datasets, calls the
physics and writes one dataset of the contract. ``run(cfg)`` returns a
``StageResult`` that the runner prints."""
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class StageResult:
    summary: str                      # what the stage did, one line, with units
    outputs: list[Path] = field(default_factory=list)
    numbers: dict = field(default_factory=dict)   # counters for tests and the report
