"""``omnisurface serve`` headless on the virtual rig, and its listening rules."""

import json
import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from app.api.client import ApiError, OmnisurfaceClient
from app.sim import make_rig
from app.surface.area import detect_projection_area
from calibration.calfile import save_calibration

REPO = Path(__file__).resolve().parents[2]
SCALE = 0.25


@pytest.fixture(scope="module")
def calib_file(tmp_path_factory):
    rig = make_rig("plane", SCALE)
    cal = rig.truth.calibration()
    cal.projection_area = detect_projection_area(rig.camera, rig.projector, cal).to_json()
    return save_calibration(cal, tmp_path_factory.mktemp("serve") / "cal.json")


def serve(args, env=None):
    return subprocess.Popen([sys.executable, "-m", "app.cli.main", "serve", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, env={**os.environ, **(env or {})})


def url_of(proc) -> str:
    line = proc.stdout.readline()
    assert "robot API at " in line, line + proc.stderr.read()
    return line.split("robot API at ")[1].split("/api/v1")[0]


def test_serve_headless_on_the_rig_and_stop_cleanly(calib_file):
    p = serve(["--calib", str(calib_file), "--surface", "plane", "--sim-scale", str(SCALE), "--port", "0",
               "--seconds", "60"])
    try:
        url = url_of(p)
        c = OmnisurfaceClient(url, client_id="t")
        r = c.put_symbol("a", kind="stop", position_mm=[100, 80], size_mm=60, color="#ff0000")
        assert r["ok"]
        s = c.status()
        assert s["calibrated"] and s["device"]["kind"] == "virtual" and s["symbols"] == 1
        assert s["correction_area_mm"][0] > 100
    finally:
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert "stopped" in out


def test_remote_listening_needs_the_flag_and_then_a_0600_token(calib_file, tmp_path):
    p = serve(["--calib", str(calib_file), "--host", "0.0.0.0", "--port", "0"])
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "--allow-remote" in err
    env = {"XDG_CONFIG_HOME": str(tmp_path)}
    p = serve(["--calib", str(calib_file), "--surface", "plane", "--sim-scale", str(SCALE), "--host", "0.0.0.0",
               "--port", "0", "--allow-remote", "--seconds", "60"], env=env)
    try:
        url = url_of(p).replace("0.0.0.0", "127.0.0.1")
        token_file = tmp_path / "omnisurface" / "api-token"
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
        with pytest.raises(ApiError) as e:
            OmnisurfaceClient(url).put_symbol("a", kind="target", position_mm=[50, 50])
        assert e.value.status == 401
        c = OmnisurfaceClient(url, token=token_file.read_text().strip())
        assert c.status()["symbols"] == 0                 # the refused request changed nothing
    finally:
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=20)


def test_a_token_file_others_can_read_is_refused(calib_file, tmp_path):
    tok = tmp_path / "omnisurface" / "api-token"
    tok.parent.mkdir(parents=True)
    tok.write_text("x" * 40)
    tok.chmod(0o644)
    p = serve(["--calib", str(calib_file), "--auth", "--port", "0"], env={"XDG_CONFIG_HOME": str(tmp_path)})
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "chmod 600" in err


def test_api_schema_command_prints_the_document():
    r = subprocess.run([sys.executable, "-m", "app.cli.main", "api-schema"], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0 and json.loads(r.stdout)["openapi"] == "3.1.0"
