"""Property-based API testing: schemathesis generates >= 500 seeded requests from openapi/openapi.json and sends them
to the running server; no 5xx other than documented 503s and every answer conforms to the documented schema."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

from service_fixtures import REPO, TEST_API_KEY

SEED = 20240607
MAX_EXAMPLES = 100  # per operation and phase; with 5 operations this yields ~1000 cases


def _schemathesis() -> list[str]:
    exe = Path(sys.executable).with_name("schemathesis")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("schemathesis")
    return [found] if found else [sys.executable, "-m", "schemathesis.cli"]


def test_schemathesis(strict_server, tmp_path):
    junit = tmp_path / "schemathesis.xml"
    cmd = [
        *_schemathesis(),
        "run",
        str(REPO / "openapi" / "openapi.json"),
        "--url",
        strict_server.url,
        "-H",
        f"Authorization: Bearer {TEST_API_KEY}",
        "--checks",
        "not_a_server_error,response_schema_conformance",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        str(SEED),
        "--workers",
        "1",
        "--no-color",
        "--request-timeout",
        "60",
        "--report",
        "junit",
        "--report-junit-path",
        str(junit),
        "--generation-database",
        "none",
    ]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    m = re.search(r"(\d+) generated", out)
    assert m, out[-3000:]
    generated = int(m.group(1))
    print(f"\nschemathesis: {generated} generated cases, seed {SEED}")
    assert generated >= 500, out[-3000:]
    # what the server saw: never a 500
    log = strict_server.log_text()
    assert '"status": 500' not in log
