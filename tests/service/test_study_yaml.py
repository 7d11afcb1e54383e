"""POST /studies takes the study file's YAML as written (the environment inline), under the
command line's YAML limits, and a misspelled key gets a "did you mean"."""

from __future__ import annotations

import pytest
import yaml

from tests.samples import ADMIN, THESIS, bearer, row_counts, study_document

API_SETTINGS = {"PREFEVAL_ADMIN_TOKEN": ADMIN}


def post_yaml(api, text: str, content_type: str = "application/yaml"):
    return api.post("/studies", content=text.encode(), headers={**bearer(ADMIN), "Content-Type": content_type})


@pytest.mark.parametrize("content_type", ["application/yaml", "text/yaml; charset=utf-8"])
def test_the_study_file_as_written_creates_the_study(api, content_type):
    environment = (THESIS / "environment.yaml").read_text()
    text = "name: pilot\nreward_observability: full\nenvironment:\n" + "".join(
        f"  {line}\n" for line in environment.splitlines()
    )
    created = post_yaml(api, text, content_type)
    assert created.status_code == 201, created.text
    as_json = api.post("/studies", json=study_document("pilot"), headers=bearer(ADMIN))
    assert as_json.status_code == 200  # the same definition as the JSON body's


def test_yaml_is_refused_as_the_command_line_refuses_it(api):
    before = row_counts(api.db)
    document = yaml.safe_dump(study_document("pilot"))
    aliased = "base: &b {kind: gridworld}\n" + document.replace("name: pilot", "name: pilot\nother: *b")
    refused = post_yaml(api, aliased)
    assert refused.status_code == 422 and "aliases (*b) are not allowed" in refused.json()["detail"]
    deep = document + "irl: " + "[" * 40 + "]" * 40 + "\n"
    refused = post_yaml(api, deep)
    assert refused.status_code == 422 and "nested more than 32 levels deep" in refused.json()["detail"]
    broken = post_yaml(api, "name: [pilot\n")
    assert broken.status_code == 422 and broken.json()["detail"].startswith("request: not valid YAML (line ")
    by_path = post_yaml(api, "name: pilot\nreward_observability: full\nenvironment: environment.yaml\n")
    assert by_path.status_code == 422 and "inline" in by_path.json()["detail"]
    assert row_counts(api.db) == before


def test_a_misspelled_key_is_named_with_the_key_meant(api):
    body = {**study_document("pilot"), "pad_wth_stay": True}
    for refused in (post_yaml(api, yaml.safe_dump(body)), api.post("/studies", json=body, headers=bearer(ADMIN))):
        assert refused.status_code == 422
        assert "request: unknown key 'pad_wth_stay' (did you mean 'pad_with_stay'?)" in refused.json()["detail"]


def test_yaml_values_are_json_values(api):
    """A date stays the text written (a date object reached the study's hash: a 500); YAML tags
    with no JSON form are refused naming the tag."""
    document = study_document("dated")
    document["description"] = "DATE"
    document["environment"] = {**document["environment"], "note": "DATE"}
    text = yaml.safe_dump(document).replace("'DATE'", "2024-01-01").replace("DATE", "2024-01-01")
    unknown = post_yaml(api, text)
    assert unknown.status_code == 422 and "unknown key 'note'" in unknown.json()["detail"]
    del document["environment"]["note"]
    made = post_yaml(api, yaml.safe_dump(document).replace("'DATE'", "2024-01-01").replace("DATE", "2024-01-01"))
    assert made.status_code == 201 and made.json()["description"] == "2024-01-01"
    for tag in ("!!binary aGVsbG8=", "!!set {a: null}"):
        refused = post_yaml(api, yaml.safe_dump(study_document("tagged")) + f"irl: {tag}\n")
        assert refused.status_code == 422 and "have no JSON form" in refused.json()["detail"], refused.text
