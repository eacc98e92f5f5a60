"""The pwm service layer, where settings meet the libraries: the settings model, the runtime (the one place that
opens the database, buffer, queue and registry), the job queue, worker and one handler per job kind, the
continual-learning scheduler, ingestion and upload intake, the training paths of the three model kinds, the model
registry, evaluation, request batching for served models, predictions along a drive, pretraining and the shipped
base models.

Dependencies point one way: ``cli -> api -> service -> {replay, worldmodel} -> perception``; inside ``service``,
modules import each other without cycles (``pyproject.toml``, ``[tool.importlinter]``).
"""
