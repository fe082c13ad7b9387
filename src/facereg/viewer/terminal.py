"""Run the correction server from a terminal: `q` stops it (asking to save unsaved changes)."""

from __future__ import annotations

import contextlib
import gc
import sys
import threading
from typing import Callable, TextIO

from facereg.errors import FaceRegError
from facereg.viewer.server import CorrectionServer


@contextlib.contextmanager
def _single_keys(stream: TextIO):
    """Keys arrive one by one without Enter while inside (a terminal only); restored on exit."""
    try:
        import termios
        import tty

        fd = stream.fileno()
        saved = termios.tcgetattr(fd)
    except (ImportError, OSError, ValueError, AttributeError):   # not a terminal, or not POSIX
        yield False
        return
    try:
        tty.setcbreak(fd)     # Ctrl+C still interrupts
        yield True
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def _read_key(stream: TextIO, single: bool) -> str | None:
    text = stream.read(1) if single else stream.readline()
    return None if text == "" else text.strip().lower()


def _watch(server: CorrectionServer, stream: TextIO, single: bool, say: Callable[[str], None]) -> None:
    while True:
        key = _read_key(stream, single)
        if key is None:              # stdin closed: the page's Quit or Ctrl+C still stop the server
            return
        if key != "q":
            continue
        session = server.session       # now: a batch review moves on from session to session
        if session.dirty:
            say(f"save the changes to {session.out_path}? [y]es / [n]o / [c]ancel ")
            answer = _read_key(stream, single)
            if answer in (None, "c", ""):
                say("still running; q to stop")
                continue
            if answer == "y":
                try:
                    session.save()
                    server.saved_on_quit = str(session.out_path)
                except FaceRegError as exc:
                    say(f"error: {exc}")
                    continue
        server.stopped_by_page.set()
        server.shutdown()
        return


def serve_until_quit(server: CorrectionServer, *, say: Callable[[str], None],
                     stdin: TextIO | None = None) -> None:
    """Serve until `q` in the terminal, the page's Quit or Ctrl+C; report what was saved via `say`."""
    stdin = sys.stdin if stdin is None else stdin
    interactive = stdin is not None and not stdin.closed and stdin.isatty()
    with _single_keys(stdin) if interactive else contextlib.nullcontext(False) as single:
        if stdin is not None and not stdin.closed:
            threading.Thread(target=_watch, args=(server, stdin, single, say), daemon=True).start()
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            server.server_close()
    session = server.session
    # Free the sessions' meshes now, while the interpreter is whole: their native search structures
    # complain (nanobind leak reports) when they are still alive at exit.
    server.session = server.batch = None
    gc.collect()
    if server.saved_on_quit:
        say(f"saved {server.saved_on_quit}")
    elif session.dirty:
        say(f"stopped; the unsaved changes were not written to {session.out_path}")
    else:
        say("stopped")
