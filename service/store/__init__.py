"""The SQL store: engines and sessions (db), the ORM (models), its Alembic migrations
(migrations/, package data) and the one place an Evaluation becomes a row and back (records).

It imports nothing of service/ above it but settings, errors and vocabulary.
"""
