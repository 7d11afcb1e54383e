"""GET results paged by cursor (keyset): the same rows as by offset, and the next cursor."""

from __future__ import annotations

from tests.samples import THESIS_SETS, bearer


def test_cursor_pages_are_the_offset_pages_and_end_with_no_cursor(api, tokens):
    sets = [dict(s, participant=f"{c}-{s['participant']}", metadata={"condition": c}) for c in "AB"
            for s in THESIS_SETS]
    for chunk in (sets[:3], sets[3:]):
        posted = api.post("/studies/thesis-sample/batches", json=chunk, headers=bearer(tokens["submit"]))
        assert posted.status_code == 202
    read = bearer(tokens["read"])

    def get(**params):
        answer = api.get("/studies/thesis-sample/results", params=params, headers=read)
        assert answer.status_code == 200, answer.text
        return answer

    by_offset = [get(limit=4, offset=k).json()["results"] for k in (0, 4)]
    first = get(limit=4).json()
    assert first["next_cursor"] == first["results"][-1]["job"] and first["total"] == 6
    second = get(limit=4, cursor=first["next_cursor"]).json()
    assert [first["results"], second["results"]] == by_offset and second["next_cursor"] is None
    assert get(limit=3).json()["next_cursor"] is not None
    assert get(limit=3, cursor=get(limit=3).json()["next_cursor"]).json()["next_cursor"] is None  # 6 = 3 + 3
    csv_page = get(limit=4, format="csv")
    assert csv_page.headers["X-Next-Cursor"] == str(first["next_cursor"]) and csv_page.headers["X-Total-Count"] == "6"
    assert "X-Next-Cursor" not in get(limit=4, cursor=first["next_cursor"], format="csv").headers
    filtered = get(limit=1, **{"metadata.condition": "B"}).json()
    after = get(limit=5, cursor=filtered["next_cursor"], **{"metadata.condition": "B"}).json()["results"]
    assert [r["participant"] for r in filtered["results"] + after] == [s["participant"] for s in sets[3:]]
    both = api.get("/studies/thesis-sample/results", params={"cursor": 1, "offset": 1}, headers=read)
    assert both.status_code == 422 and "cursor or offset" in both.json()["detail"]
