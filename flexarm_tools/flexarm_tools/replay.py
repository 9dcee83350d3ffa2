"""Placeholder for the `replay` executable (created by the packaging setup; replace me)."""
import sys


def main(argv=None):
    print('flexarm_tools replay: not implemented', file=sys.stderr)
    return 1


if __name__ == '__main__':
    sys.exit(main())
