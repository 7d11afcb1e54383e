"""The SQL store: engines and sessions (db), the ORM (models), its Alembic migrations
(migrations/, package data), the one place an Evaluation becomes a row and back (records),
and the one place a resolved demonstration set becomes its row's bytes and back (resolved).

It imports nothing of service/ above it but settings, errors and vocabulary.
"""
