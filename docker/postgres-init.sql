-- Run by the postgres image once, when its volume is first initialised (as POSTGRES_USER):
-- the MLflow tracking server's own role and database, apart from prefeval's. Both use Alembic
-- and an `alembic_version` table, so they must never share a database.
CREATE ROLE mlflow LOGIN PASSWORD 'mlflow';
CREATE DATABASE mlflow OWNER mlflow;
