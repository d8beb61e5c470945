"""Property-based conformance of the live service to its own OpenAPI document (schemathesis).

Every operation, inputs generated from the live schema: no 5xx, and every status code,
content type and body as declared.
"""

from __future__ import annotations

import re

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app
from service.settings import Settings

pytestmark = pytest.mark.slow

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
OPERATION_IDS = [
    op["operationId"] for path in create_app(Settings(workers=1)).openapi()["paths"].values() for op in path.values()
]


@pytest.fixture(scope="module")
def api_schema(live_server):
    return schemathesis.openapi.from_url(f"{live_server}/openapi.json")


def test_live_schema_has_every_operation(api_schema):
    live = {op.ok().definition.raw.get("operationId") for op in api_schema.get_all_operations()}
    assert live == set(OPERATION_IDS)


@pytest.mark.parametrize("operation_id", OPERATION_IDS)
def test_operation_conforms(api_schema, operation_id):
    operation = api_schema.find_operation_by_id(operation_id)

    @settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(case=operation.as_strategy())
    def check(case):
        case.call_and_validate(checks=CHECKS)

    check()


def test_the_whole_api_under_the_schemathesis_cli_for_twenty_seconds(tmp_path):
    """Every phase (examples, coverage, fuzzing, stateful), two workers, 20 s, against a
    server with default settings but a solver time limit of 2 s: no failure, no network error. A
    request may take schemathesis' default 10 s on an idle machine, stretched as this session's
    measured starts are (a loaded machine makes every request slower, not the service wrong); a
    valid request may ask for a long solve (an IPOPT identify at 16² × 32 took 13.5 s idle), and
    the limit, which ends a solve with its best iterate and a 200, keeps it within that. The two
    departures from its checks' defaults are in tests/schemathesis.toml, with their reasons."""
    import subprocess
    import sys
    from pathlib import Path

    from tests.conftest import ROOT, start_bound, start_server, stop_server

    proc, url = start_server(
        [str(Path(sys.executable).with_name("densitrack")), "serve"], env={"DENSITRACK_SOLVER_TIME_LIMIT": "2"}
    )
    # start_bound() is 60 s (10 s of requests) until starts measured in this session exceed 6 s
    request_timeout = 10.0 * start_bound() / 60.0
    try:
        exe = Path(sys.executable).with_name("schemathesis")
        done = subprocess.run(
            [
                str(exe),
                "--config-file",
                str(ROOT / "tests" / "schemathesis.toml"),
                "run",
                f"{url}/openapi.json",
                "--workers",
                "2",
                "--max-time",
                "20",
                "--request-timeout",
                f"{request_timeout:.1f}",
            ],
            capture_output=True,
            text=True,
            timeout=400,
            cwd=tmp_path,
            check=False,
        )
    finally:
        stop_server(proc)
    out = done.stdout
    report = f"exit {done.returncode}\n{out[-6000:]}\n{done.stderr[-2000:]}"
    assert "Network Error" not in out and "Failures:" not in out, report
    if done.returncode != 0:
        # the one error the tool may report of itself: CPython 3.11's AST depth guard tripping in
        # hypothesis' description of its own filter lambdas (while generating, no request sent)
        errors = re.findall(r"🚫 ([A-Za-z ]+): \d+", out.split("SUMMARY", 1)[-1])
        tool_bug = "AST constructor recursion depth mismatch" in out and "hypothesis/internal/lambda_sources" in out
        assert set(errors) <= {"Runtime Error"} and tool_bug, report
