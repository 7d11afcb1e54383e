"""Migration 0011: the episode a session plays where the server steps; down again, the column
goes and the session stays, up again, it plays nothing."""

from __future__ import annotations

from service.store.models import ParticipationSession
from tests.service.test_migration_0010 import session_columns_down_to, up_again


def test_migration_0011_adds_the_episode_in_play_and_goes_back(empty_settings):
    columns = session_columns_down_to(empty_settings, "0010")
    assert "playing" not in columns and "comparisons" in columns
    assert up_again(empty_settings, ParticipationSession.playing) == [None]
