# The prefeval image: the `prefeval` command (workers, migrations, the CLI) and, since it has
# mlflow and psycopg 3, the MLflow tracking server of docker-compose.yml.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# torch first, pinned, from the CPU index: the project's loose `torch` requirement is then
# already met, so pip never pulls a multi-GB CUDA build. Its own layer, cached across code edits.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /app
COPY . /app
# Editable, so that the Alembic `migrations/` folder at the repository root stays next to the
# packages that look for it.
RUN pip install -e .

# Not root. /mlartifacts is created here, owned by that user, so that the named volume
# docker-compose.yml mounts there (MLflow's artifact store) starts out writable by it.
RUN useradd --create-home --uid 1000 --user-group prefeval \
    && mkdir -p /mlartifacts \
    && chown prefeval:prefeval /mlartifacts
USER prefeval

CMD ["prefeval", "--help"]
