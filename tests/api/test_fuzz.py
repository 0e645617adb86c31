"""Fuzz the running service with schemathesis against its own OpenAPI schema, on
loopback, bounded in count and time (every check schemathesis has, except the ones
that need several users or an auth scheme to compare)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from api_fakes import make_service

HERE = Path(__file__).resolve().parent
ST = Path(sys.executable).with_name("st")


@pytest.mark.skipif(not ST.is_file(), reason="schemathesis is not installed (pip install -e '.[test]')")
def test_schemathesis_finds_no_failure(tmp_path):
    svc, url, pipe = make_service(rate=10000.0, burst=10000.0)
    try:
        cmd = [str(ST), "--config-file", str(HERE / "schemathesis.toml"), "run", url + "/api/v1/openapi.json",
               "--checks", "all", "--exclude-checks", "ignored_auth,object_level_authorization",
               "--max-examples", os.environ.get("OMNI_FUZZ_EXAMPLES", "12"), "--seed", "7", "--workers", "1",
               "--max-time", os.environ.get("OMNI_FUZZ_SECONDS", "30"), "--request-timeout", "10",
               "--suppress-health-check", "all"]
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    finally:
        svc.stop()
    tail = r.stdout[-6000:]
    m = re.search(r"(\d+) generated", r.stdout)
    assert m and int(m.group(1)) > 200, tail
    print(f"\nschemathesis: {m.group(0)}; {svc.requests} requests reached the service")
    assert r.returncode == 0, tail
    assert "No issues found" in r.stdout or "passed" in r.stdout, tail
