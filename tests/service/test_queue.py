"""The Celery app as the service configures it."""

from __future__ import annotations

from service.queue import app, configure
from service.settings import Settings


def test_a_new_broker_gets_new_connection_and_producer_pools(tmp_path):
    """Once a pool was made for one broker, publishing after a reconfiguration must reach the new one."""
    refused = Settings.from_env({"PREFEVAL_BROKER_URL": "redis://127.0.0.1:1/0"}, cwd=tmp_path)
    configure(refused)
    assert app.producer_pool is not None  # the pools exist, for the refused broker
    configure(refused.replace(broker_url="memory://"))
    with app.producer_or_acquire() as producer:
        assert producer.connection.as_uri().startswith("memory://")
