"""Celery tasks and the worker runtime."""
