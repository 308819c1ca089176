"""Every list in the OpenAPI document is one page shape (the document does not depend on the database, so this
module runs on the default backend only, apart from tests/api/test_pages.py which runs on both)."""
from __future__ import annotations


def test_every_list_in_the_openapi_document_is_a_page(client):
    doc = client.get("/openapi.json").json()
    schemas = doc["components"]["schemas"]

    def resolve(s):
        return schemas[s["$ref"].rsplit("/", 1)[-1]] if "$ref" in s else s

    pages = 0
    for path, ops in doc["paths"].items():
        get = ops.get("get")
        body = (get or {}).get("responses", {}).get("200", {}).get("content", {}).get("application/json")
        if not body or "schema" not in body:
            continue
        schema = resolve(body["schema"])
        assert schema.get("type") != "array", f"{path} answers a bare list, not a page"
        if "next_cursor" not in schema.get("properties", {}):
            continue
        pages += 1
        assert schema["properties"]["next_cursor"]["description"] == \
            "pass as `cursor` for the next page; null on the last page", path
        params = {p["name"]: p["schema"] for p in get["parameters"]}
        assert "offset" not in params, path
        limit = params["limit"]
        assert (limit["minimum"], limit["maximum"]) == (1, 1000), path
        assert max(s.get("maxLength", 0) for s in params["cursor"]["anyOf"]) == 500, path
    assert pages == 10
