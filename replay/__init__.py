"""The SQL-indexed replay buffer: schema and migrations, blob store, samplers, capacity, statistics.

Never imports torch models.
"""

import logging

# Alembic announces each plugin it registers, at INFO, when it is imported: noise on every pwm start. Set before
# replay.migrate imports alembic (this package module always runs first).
logging.getLogger("alembic.runtime.plugins").setLevel(logging.WARNING)
