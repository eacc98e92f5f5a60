"""The SQL-indexed replay buffer: schema and migrations, blob store, samplers, capacity, statistics.

Never imports torch models.
"""
