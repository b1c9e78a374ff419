"""The `raster` command line (click); thin: it parses options and calls raster."""
import signal

# Signals received while the command line is still importing (click, numpy, OpenImageIO, Dr.Jit:
# 0.3 s of a cold start), noted rather than raised, so that a Ctrl-C then is one line and exit
# code 130 like any other, not a traceback from inside an import; cli.main.run acts on them first.
EARLY_SIGNALS: list = []


def _note(signum, frame):
    EARLY_SIGNALS.append(signum)


def note_signals() -> None:
    """Note SIGINT and SIGTERM until cli.main.run installs the handlers that stop the command."""
    signal.signal(signal.SIGINT, _note)
    signal.signal(signal.SIGTERM, _note)


def run() -> None:
    """The `raster` console script: signals are noted from here on, then the command line is imported."""
    note_signals()
    from .main import run as main_run
    main_run()
