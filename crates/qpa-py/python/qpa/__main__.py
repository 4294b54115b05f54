import sys

from qpa._qpa import main


def run():
    """The `qpa` command of the wheel: the command line of `python -m qpa`."""
    sys.exit(main(["qpa", *sys.argv[1:]]))


if __name__ == "__main__":
    run()
