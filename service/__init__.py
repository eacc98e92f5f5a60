"""The pwm service layer: settings, the runtime (the one place that opens the database, buffer, queue and
registry), jobs and their handlers, ingestion into the buffer, training orchestration, the model registry and
serving. The ``pwm`` command line lives in ``cli/``, the HTTP API in ``api/``.

Dependencies point one way: ``cli -> api -> service -> {replay, worldmodel} -> perception``; inside ``service``,
modules import each other without cycles (``pyproject.toml``, ``[tool.importlinter]``).
"""
