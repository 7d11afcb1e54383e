# The prefeval image: the `prefeval` command (workers, migrations, the CLI) and, since it has
# mlflow and psycopg 3, the MLflow tracking server of docker-compose.yml.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# torch first, pinned, from the CPU index, without its dependencies: the runtime lock has
# them, and the project's `torch` requirement is then already met, so pip never pulls a
# multi-GB CUDA build. Its own layer, cached across code and lock edits.
RUN pip install --no-deps torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /app
# The locked dependencies (make lock), hashed, before the code: a code edit leaves this layer
# cached, only a lock edit rebuilds it.
COPY requirements/runtime.txt /app/requirements/runtime.txt
RUN pip install --require-hashes -r requirements/runtime.txt

COPY . /app
# Not editable, and no dependencies left to fetch: the Alembic scripts are package data
# (service/store/migrations/), and pip check fails the build on a lock that misses one.
RUN pip install --no-deps . && pip check

# Not root. /mlartifacts is created here, owned by that user, so that the named volume
# docker-compose.yml mounts there (MLflow's artifact store) starts out writable by it.
RUN useradd --create-home --uid 1000 --user-group prefeval \
    && mkdir -p /mlartifacts \
    && chown prefeval:prefeval /mlartifacts
USER prefeval

CMD ["prefeval", "--help"]
