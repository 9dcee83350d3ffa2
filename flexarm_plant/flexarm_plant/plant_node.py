"""Placeholder for the `plant_node` executable (created by the packaging setup; replace me)."""
import sys


def main(argv=None):
    print('flexarm_plant plant_node: not implemented', file=sys.stderr)
    return 1


if __name__ == '__main__':
    sys.exit(main())
