"""The `raster` command line (click); thin: it parses options and calls raster."""
import gc
import signal

# Signals received while the command line is still importing (click, numpy, OpenImageIO, Dr.Jit:
# 0.3 s of a cold start), noted rather than raised, so that a Ctrl-C then is one line and exit
# code 130 like any other, not a traceback from inside an import; cli.main.run acts on them first.
EARLY_SIGNALS: list = []


def _note(signum, frame):
    EARLY_SIGNALS.append(signum)


def starting() -> None:
    """What both entry points (the console script, python -m cli.main) do before their imports.

    SIGINT and SIGTERM are noted, until cli.main.run installs the handlers that stop the command.
    The cyclic garbage collector is paused: imports make objects that live as long as the process,
    not garbage cycles, and each collection meanwhile traverses all of them (46 collections, 11-12
    ms of a cold `raster render`). cli.main.run freezes what the imports made, so that no later
    collection traverses it either, and resumes the collector."""
    signal.signal(signal.SIGINT, _note)
    signal.signal(signal.SIGTERM, _note)
    gc.disable()


def run() -> None:
    """The `raster` console script: signals are noted from here on, the collector paused, then the
    command line is imported."""
    starting()
    from .main import run as main_run
    main_run()
