"""The generator's errors and its interruption."""

from __future__ import annotations

from pathlib import Path

import common.jobs


class GeneratorError(RuntimeError):
    """A refusal the user must act on (another generator, another dataset at that path)."""


class Interrupted(common.jobs.Interrupted):
    """The run was stopped by SIGINT (Ctrl-C) or SIGTERM; every finished roll is kept (whole
    shards, and the first rolls of unfinished ones as parts)."""

    def __init__(self, signum: int, kept: int, total: int, out: Path) -> None:
        super().__init__(signum, kept, total, out)
        self.kept, self.total, self.out = kept, total, out

    def __str__(self) -> str:
        return (f"{self.what_stopped}: {self.kept} of {self.total} rolls kept in {self.out} "
                "(every roll that finished); rerun the same command to resume")


class ShardAborted(Exception):
    """A worker stopped its shard (SIGTERM); the rolls it had finished are kept as a part, the
    shard's temporary file is removed."""


class CodeMismatchError(RuntimeError):
    """A worker runs other etroll code than the driver (its rolls would differ silently)."""
