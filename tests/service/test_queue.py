"""The Celery app as the service configures it."""

from __future__ import annotations

import pytest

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


def test_the_app_holds_celerys_configuration_only_and_each_context_points_it_at_its_broker(tmp_path):
    from service.context import Context
    from service.queue import celery_configuration

    memory = Settings.from_env({"PREFEVAL_BROKER_URL": "memory://", "PREFEVAL_QUEUE": "one"}, cwd=tmp_path)
    redis = memory.replace(broker_url="redis://127.0.0.1:1/0", queue="two")
    first, second = Context.of(memory), Context.of(redis)
    assert second.queue.conf.broker_url == "redis://127.0.0.1:1/0" and app.conf.task_default_queue == "two"
    assert first.queue.conf.broker_url == "memory://" and app.conf.task_default_queue == "one"
    assert "prefeval_settings" not in app.conf and set(celery_configuration(memory)) <= set(app.conf)


def test_a_publish_to_a_refused_broker_gives_up_after_the_broker_timeout(tmp_path):
    """PREFEVAL_BROKER_TIMEOUT_SECONDS bounds how long a submit keeps trying (kombu's retry
    loop runs until the connect timeout): the request is answered, not held."""
    import time

    from kombu.exceptions import OperationalError

    from service.context import Context

    settings = Settings.from_env(
        {"PREFEVAL_BROKER_URL": "redis://127.0.0.1:1/0", "PREFEVAL_BROKER_TIMEOUT_SECONDS": "0.3"}, cwd=tmp_path
    )
    assert configure(settings).conf.broker_connection_timeout == 0.3
    context = Context.of(settings)
    started = time.monotonic()
    with pytest.raises(OperationalError, match="Connection refused"):
        context.queue.send_task("prefeval.none", args=[], retry=False)  # as publish sends
    # Against the default of 5 s, which a 6-second retry loop showed before the setting.
    assert time.monotonic() - started < 3
