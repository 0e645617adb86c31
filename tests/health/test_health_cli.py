"""``omnisurface sim bump``: refusals in one line, before any work."""

from app.cli.main import main


def test_health_sim_bump_refuses_bad_input_in_one_line(capsys):
    assert main(["sim", "bump", "--rotate-deg", "9"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("omnisurface: error: argument --rotate-deg: must be between -5 and 5") and "\n" not in err
    assert main(["sim", "bump", "--still-s", "nan"]) == 2
    assert "--still-s" in capsys.readouterr().err
    assert main(["sim", "bump", "--calib", "/nonexistent/cal.json", "--scale", "0.25"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("omnisurface: error: ") and "cal.json" in err and "\n" not in err
