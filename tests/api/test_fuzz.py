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
               # (15 s: ~1400 cases here, the suite's 10-minute budget; OMNI_FUZZ_SECONDS for more)
               "--max-time", os.environ.get("OMNI_FUZZ_SECONDS", "15"), "--request-timeout", "10",
               "--suppress-health-check", "all"]
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    finally:
        svc.stop()
    tail = r.stdout[-6000:]
    m = re.search(r"(\d+) generated", r.stdout)
    assert m and int(m.group(1)) > 200, tail
    print(f"\nschemathesis: {m.group(0)}; {svc.requests} requests reached the service")
    assert r.returncode == 0, tail
    # no check failed and nothing errored: the final line names one warning and nothing else
    # (a failure or an error would be named there too; "N passed" is printed beside them)
    assert re.search(r"=+ 1 warning in [0-9.]+s =+\s*$", r.stdout), tail
    # ... that three operations mostly answer 422 to schema-valid data, the ones whose
    # inputs JSON Schema cannot fully say (schemathesis.toml: an image that must decode,
    # a matrix that must be rigid, point pairs that must register)
    assert "Schema validation mismatch: 3 operations mostly rejected generated data" in r.stdout, tail
    warned = set(re.findall(r"^\s+- ((?:GET|PUT|POST|DELETE|PATCH) /\S+)$", r.stdout, re.M))
    assert warned == {"PUT /api/v1/image", "PUT /api/v1/robot-frame", "POST /api/v1/robot-frame/register"}, tail
