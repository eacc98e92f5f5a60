"""The pwm service layer: settings, the CLI, jobs, ingestion, training orchestration, registry and serving glue.

Dependencies point one way: ``api -> service -> {perception, replay, worldmodel}``.
"""
