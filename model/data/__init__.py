"""Training data: the record format the simulator writes and training reads.

It lives in the model package so that training never depends on the simulator. See
:mod:`.records` for the shard layout.
"""

from .records import (
    REASONS,
    GraspRecords,
    Shard,
    read_shard,
    shard_name,
    write_shard,
)

__all__ = ["REASONS", "GraspRecords", "Shard", "read_shard", "shard_name", "write_shard"]
