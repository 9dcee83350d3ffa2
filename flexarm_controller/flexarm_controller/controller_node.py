"""Placeholder for the `controller_node` executable (created by the packaging setup; replace me)."""
import sys


def main(argv=None):
    print('flexarm_controller controller_node: not implemented', file=sys.stderr)
    return 1


if __name__ == '__main__':
    sys.exit(main())
