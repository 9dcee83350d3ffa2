"""The argument parser of every user-facing command (scripts/simulate, sweep, run, bench,
check_driver, soak, replay, plot and the ``python -m`` tools): argparse with the project's
bad-input rule, one line on stderr naming the option and the value, exit code 2.

Plain argparse prints its whole usage block before the message (`scripts/run --timeout abc`:
a dozen lines for one bad value). Standard library only: the first-use check
(flexarm_tools.precheck) runs the commands' parsers before numpy is installed.
"""
from __future__ import annotations

import argparse
import sys


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line, ``PROG: MESSAGE (see --help)``, and exit code 2
    (argparse itself prints the usage block first). Subparsers are of this class too."""

    def error(self, message):
        print(f"{self.prog}: {message} (see --help)", file=sys.stderr)
        raise SystemExit(2)
