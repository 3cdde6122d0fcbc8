"""Celery workers: thin adapters from job ids to lens_core functions."""
