"""schemathesis against the running server's own OpenAPI schema: random requests to every route
(random ids, bodies, query values), with the token: the server never answers 5xx (but the
documented 503 at the session limit), and it is still healthy after. Loopback only, 25 examples
a route."""

import httpx
import pytest
from serving import AUTH, Server

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402


@pytest.fixture(scope="module")
def server(tiny_model, tmp_path_factory):
    s = Server(tiny_model, tmp_path_factory.mktemp("schema"), max_sessions=3, idle_timeout=5)
    yield s
    s.stop()


def test_random_requests_from_the_schema_never_get_a_server_error(server):
    schema = schemathesis.openapi.from_url(server.url + "/openapi.json", headers=AUTH)
    failures, calls = [], 0
    for op in schema.get_all_operations():
        operation = op.ok()
        strategy = operation.as_strategy()

        @settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        @given(case=strategy)
        def run(case):
            nonlocal calls
            calls += 1
            response = case.call(base_url=server.url, headers=AUTH, timeout=30)
            at_limit = (
                response.status_code == 503 and "at its limit" in response.text
            )  # documented: DELETE one or try later
            if response.status_code >= 500 and not at_limit:
                failures.append(f"{case.method} {case.formatted_path}: {response.status_code} {response.text[:200]}")

        run()
        # the sessions the fuzzer created go, so the server stays under its session limit
        for s in httpx.get(server.url + "/v1/sessions", headers=AUTH).json()["sessions"]:
            httpx.delete(server.url + f"/v1/sessions/{s['session_id']}", headers=AUTH)
    assert calls > 100
    assert failures == []
    assert httpx.get(server.url + "/healthz").status_code == 200
