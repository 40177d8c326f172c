"""Property-based run of the whole OpenAPI schema in process (``schemathesis.openapi.from_asgi``):
no 5xx and no response that violates the schema, for every operation. The app requires a token,
so schemathesis also checks that invalid or missing credentials are refused."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import checks

from service.app import create_app
from service.settings import ServiceSettings
from tests.service.conftest import TOKEN

OPERATIONS = [("POST", "/v1/act"), ("POST", "/v1/sessions"), ("POST", "/v1/sessions/{session_id}/step"),
              ("DELETE", "/v1/sessions/{session_id}"), ("GET", "/v1/model"), ("GET", "/metrics"),
              ("GET", "/healthz"), ("GET", "/readyz")]


@pytest.fixture(scope="module")
def api_schema(model_path):
    from fastapi.testclient import TestClient

    # dls-plan sessions with one straight and one detour plan per run: what they answer, not how well they plan
    app = create_app(ServiceSettings(model_path=model_path, max_sessions=64, session_idle_s=30, api_token=TOKEN,
                                     plan_seeds=1, plan_via_seeds=1))
    with TestClient(app):  # runs the lifespan: the model is loaded as in production
        # With a token set the schema is behind it too (docs/service.md, "Who may do what").
        yield schemathesis.openapi.from_asgi("/openapi.json", app, headers={"Authorization": f"Bearer {TOKEN}"})


def test_schema_lists_every_operation(api_schema) -> None:
    found = {(r.ok().method.upper(), r.ok().path) for r in api_schema.get_all_operations()}
    assert found == set(OPERATIONS)


@pytest.mark.parametrize(("method", "path"), OPERATIONS)
def test_operation_conforms_to_its_schema(api_schema, method: str, path: str) -> None:
    operation = api_schema[path][method]

    @given(case=operation.as_strategy())
    @settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    def run(case) -> None:
        # Every default check except positive_data_acceptance: JSON Schema cannot say "unit
        # quaternion" or "inside the model's target domain", so schema-valid bodies may rightly be 422.
        case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"},
                              excluded_checks=[checks.positive_data_acceptance])

    run()


def test_stateful_session_workflows(api_schema) -> None:
    """Schemathesis follows the OpenAPI links create → step → delete with real session ids."""
    base = api_schema.as_state_machine()

    class Workflow(base):  # type: ignore[misc, valid-type]
        def get_call_kwargs(self, case):
            return {"headers": {"Authorization": f"Bearer {TOKEN}"}}

        def validate_response(self, response, case, additional_checks=None, **kwargs):
            case.validate_response(response, excluded_checks=[checks.positive_data_acceptance],
                                   headers={"Authorization": f"Bearer {TOKEN}"}, transport_kwargs=kwargs or None)

    requests = api_schema.app.state.ffsm.metrics.requests
    before = requests[("/v1/sessions/{session_id}/step", "POST", 200)]
    Workflow.run(settings=settings(max_examples=25, stateful_step_count=6, deadline=None,
                                   suppress_health_check=list(HealthCheck), derandomize=True))
    # The links were followed: steps of sessions that exist succeeded.
    assert requests[("/v1/sessions/{session_id}/step", "POST", 200)] > before
