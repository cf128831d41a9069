"""schemathesis against the live server's /openapi.json (docs/openapi.json): generated
requests for every native operation, bounded in number and seeded; the server must never
answer 5xx, and every answer must match the documented status codes, content types and
schemas."""

import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_schemathesis_finds_no_server_errors_and_no_schema_violations(sea_server, tmp_path):
    run = subprocess.run(
        [str(REPO / ".venv-test" / "bin" / "schemathesis"), "run", f"http://{sea_server.http}/openapi.json",
         "--checks", "not_a_server_error,response_schema_conformance,status_code_conformance,content_type_conformance",
         "--max-examples", "20", "--seed", "1", "--phases", "examples,coverage,fuzzing",
         "--generation-database", "none", "--request-timeout", "30"],
        cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "passed" in run.stdout and "failed" not in run.stdout.split("SUMMARY")[-1].lower()
