"""What every subcommand shares: the one-line error and the result printer."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path


def fail(msg: str) -> int:
    """Say ``omnisurface: error: MSG`` on stderr; the exit status for a refused input (2)."""
    print(f"omnisurface: error: {msg}", file=sys.stderr)
    return 2


def unknown_command(word: str, choices, prog: str = "omnisurface") -> str:
    """The refusal of a command that does not exist: ``unknown command 'WORD' (choose from ...)``."""
    where = "" if prog == "omnisurface" else f" of {prog}"
    return f"unknown command {word!r}{where} (choose from {', '.join(choices)})"


class CliHelpFormatter(argparse.HelpFormatter):
    """argparse's help, with room for the longest subcommand name: argparse leaves out the
    indent of the subcommands when it measures them, so a long name (``error-budget``)
    would push its help onto a second line."""

    def add_argument(self, action) -> None:
        super().add_argument(action)
        if isinstance(action, argparse._SubParsersAction) and action.help is not argparse.SUPPRESS:
            longest = max((len(name) for name in action.choices), default=0)
            self._action_max_length = max(self._action_max_length,
                                          longest + self._current_indent + 2 * self._indent_increment)


class CliParser(argparse.ArgumentParser):
    """argparse with the app's refusal: one line ``omnisurface: error: MSG (see PROG --help)``
    and exit status 2, for every subcommand (subparsers inherit the class); an unknown
    subcommand is ``unknown command 'WORD' (choose from ...)``."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", CliHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction) and message.startswith(
                    f"argument {action.metavar or action.dest}: invalid choice: "):
                word = message.split("invalid choice: ", 1)[1].split(" (choose from", 1)[0].strip("'\"")
                raise SystemExit(fail(unknown_command(word, action.choices, self.prog)))
        raise SystemExit(fail(f"{' '.join(message.split())} (see {self.prog} --help)"))


# --- argparse ``type=`` validators: each refuses a bad value in one line, before any work ----------

def _number(text: str, kind, what: str):
    try:
        v = kind(text.strip())
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    return v


def int_in(lo: int, hi: int | None = None):
    """A whole number ``lo <= n (<= hi)``."""
    def parse(text: str) -> int:
        v = _number(text, int, "a whole number")
        if v < lo or (hi is not None and v > hi):
            rng = f"at least {lo}" if hi is None else f"between {lo} and {hi}"
            raise argparse.ArgumentTypeError(f"must be {rng}, got {text.strip()}")
        return v
    parse.__name__ = "whole number"
    return parse


#: a count of at least 1 (frames, points, poses, jobs, threads, ...)
positive_int = int_in(1)
#: a seed: numpy's generators take only non-negative ones
seed_int = int_in(0, 2**32 - 1)


def finite_float(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False):
    """A finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``); NaN and inf refused."""
    def parse(text: str) -> float:
        v = _number(text, float, "a number")
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text.strip()}")
        below = lo is not None and (v <= lo if lo_open else v < lo)
        if below or (hi is not None and v > hi):
            if lo is not None and hi is not None and not lo_open:
                rng = f"between {lo:g} and {hi:g}"
            else:
                left = "" if lo is None else (f"> {lo:g}" if lo_open else f">= {lo:g}")
                rng = " and ".join(x for x in (left, "" if hi is None else f"<= {hi:g}") if x)
            raise argparse.ArgumentTypeError(f"must be {rng}, got {text.strip()}")
        return v
    parse.__name__ = "number"
    return parse


#: ``--scale`` / ``--sim-scale`` of the virtual rig: 0.1 (a 128x72 colour camera) to 2 (2560x1440)
rig_scale = finite_float(0.1, 2.0)


def spacing_mm(text: str) -> float:
    """``--spacing`` of a ``.npy`` height map, in the range :mod:`app.sim.surfaces` takes."""
    from app.sim.surfaces import SPACING_RANGE_MM

    return finite_float(*SPACING_RANGE_MM)(text)


def size_wxh(lo: int, hi: int):
    """``WIDTHxHEIGHT`` in pixels, each side in ``[lo, hi]``; gives ``(w, h)``."""
    def parse(text: str) -> tuple[int, int]:
        parts = text.strip().lower().split("x")
        try:
            if len(parts) != 2:
                raise ValueError
            w, h = (int(v) for v in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels, e.g. 1920x1080, got {text!r}") \
                from None
        if not (lo <= w <= hi and lo <= h <= hi):
            raise argparse.ArgumentTypeError(f"each side must be {lo} to {hi} px, got {w}x{h}")
        return w, h
    parse.__name__ = "size"
    return parse


def board_spec(text: str) -> str:
    """A board spec :class:`calibration.boards.BoardSpec` accepts (given back as written)."""
    from calibration.boards import BoardSpec

    try:
        BoardSpec.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text.strip()


def nonempty(text: str) -> str:
    """A string that is not empty or blank (a surface name, a rig, a list)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must not be empty")
    return text.strip()


# --- where results go: checked before the work, and never lost after it -----------------------------

def _existing_ancestor(path: Path) -> Path:
    a = path.absolute()
    while not a.exists() and a != a.parent:
        a = a.parent
    return a


def _probe_folder(folder: Path, path: Path) -> None:
    """Refuse (ValueError) when no file can be created in ``folder`` (the folder ``path``
    goes into, or the nearest one that exists)."""
    if not folder.is_dir():
        raise ValueError(f"cannot write {path}: {folder} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".omnisurface-probe-", dir=folder)
    except OSError as exc:
        raise ValueError(f"cannot write {path}: {folder} is not writable ({exc.strerror or exc})") from None
    os.close(fd)
    Path(probe).unlink(missing_ok=True)


def check_out_file(path: Path, example: str = "result.json") -> None:
    """Refuse (ValueError) an output file before the work that makes it: a folder, something
    other than a plain file, or in a folder that cannot be written (tried with a probe file).
    An existing plain file is left to the command's own policy (``--overwrite`` or a backup)."""
    path = Path(path)
    if not str(path).strip():
        raise ValueError("the output file name is empty")
    if path.is_dir():
        raise ValueError(f"{path} is a folder: give a file name, e.g. {path / example}")
    if path.exists() and not path.is_file():
        raise ValueError(f"{path} is not a plain file (a device or a pipe?): give a file name")
    _probe_folder(_existing_ancestor(path.parent), path)


def check_out_dir(path: Path) -> None:
    """Refuse (ValueError) an output folder that is a file, or that cannot be created or written."""
    path = Path(path)
    if not str(path).strip():
        raise ValueError("the output folder name is empty")
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path} is a file, not a folder: --out names the folder the files are written to")
    _probe_folder(_existing_ancestor(path), path)


def save_with_fallback(save, path: Path) -> tuple[Path, str | None]:
    """``save(path)`` (which writes and returns the path written); when that fails (the
    disk filled, the folder went away after a long solve), the same ``save`` to
    ``STEM.unsaved-DATE.SUFFIX`` beside it, else in the temp folder, so the result is
    not lost. Returns ``(path written, None)`` or ``(fallback written, why)``; raises the
    first error when no place takes it."""
    path = Path(path)
    try:
        return Path(save(path)), None
    except OSError as exc:
        first = exc
    name = f"{path.stem}.unsaved-{time.strftime('%Y%m%d-%H%M%S')}{path.suffix}"
    for folder in (path.parent, Path(tempfile.gettempdir())):
        try:
            written = Path(save(folder / name))
        except OSError:
            continue
        return written, f"could not write {path} ({first.strerror or first}); the result is saved in {written}"
    raise first


def add_realism_arguments(p) -> None:
    """``--realism`` and ``--device-seed`` of a command that takes the virtual rig: how it
    errs (default ``app.sim.realism.COMMAND_REALISM``, the realistic rig) and which
    simulated device it is (its fixed errors; frame noise comes from ``--seed``). An
    unknown source is refused in one line."""
    from app.sim.realism import COMMAND_REALISM, IDEAL, REALISTIC, SOURCES, parse_realism

    def realism(text: str) -> str:
        try:
            parse_realism(text)
        except ValueError as exc:
            raise SystemExit(fail(f"--realism: {exc}")) from None
        return text.strip()

    p.add_argument("--realism", type=realism, default=COMMAND_REALISM, metavar=f"{IDEAL}|{REALISTIC}|SRC,SRC",
                   help=f"how the virtual rig errs (default {COMMAND_REALISM}): {IDEAL} (none), {REALISTIC} (all), "
                        f"or some of {', '.join(SOURCES)} (docs/virtual-rig.md, Realism)")
    p.add_argument("--device-seed", type=seed_int, default=0, metavar="N",
                   help="which simulated device: its fixed errors (factory calibration, depth pattern, lens, print) "
                        "are drawn from N (default 0); frame noise comes from --seed")

    def rig_file(text: str):
        from app.sim.rigfile import RigFileError, load_rig_file

        try:
            return load_rig_file(text)
        except RigFileError as exc:
            raise SystemExit(fail(f"--rig-config: {exc}")) from None

    p.add_argument("--rig-config", type=rig_file, default="default", metavar="NAME|FILE.json",
                   help="the virtual rig's set-up: a preset (default, paper, d435, d415) or a rig file: sensors, "
                        "projector, placement (docs/virtual-rig.md, Rig description files)")


def add_albedo_argument(p) -> None:
    """``--albedo NAME|FILE.png`` (and ``--albedo-width MM``) of a command that takes the
    virtual rig: the surface's texture (app/sim/albedo.py); an unknown name or an unreadable
    file is refused in one line."""
    from app.sim.albedo import ALBEDO_NAMES, DEFAULT_IMAGE_WIDTH_MM

    p.add_argument("--albedo", type=nonempty, default=None, metavar="NAME|FILE.png",
                   help=f"the surface's texture: {', '.join(ALBEDO_NAMES)}, or an image laid on it "
                        "(default: the surface's own)")
    p.add_argument("--albedo-width", type=finite_float(1.0, 1e5), default=DEFAULT_IMAGE_WIDTH_MM, metavar="MM",
                   help=f"width an --albedo image spans, centred (default {DEFAULT_IMAGE_WIDTH_MM:g} mm)")


def add_safety_arguments(p) -> None:
    """``--safety-stale-ms`` of a command that projects live (``serve``, the GUI): the
    fail-closed limit (app/live/safety.py, docs/safety.md)."""
    from app.live.safety import STALE_MS_HELP, STALE_MS_RANGE

    p.add_argument("--safety-stale-ms", type=finite_float(*STALE_MS_RANGE), default=100.0, metavar="MS",
                   help=STALE_MS_HELP)


def print_result(res: dict, as_json: bool, width: int = 20) -> None:
    """One JSON object on stdout, or one ``key value`` line per field."""
    if as_json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:{width}s} {v}")
